// Shared by the console pages: the access token, this tab's owner id, and JSON calls to the API.
"use strict";
const GRAFT = (() => {
  const params = new URLSearchParams(location.search);
  if (params.get("token")) localStorage.setItem("graft_token", params.get("token"));
  const token = localStorage.getItem("graft_token");
  // One owner per tab: the OverrideChannel lets only the tab that took over drive.
  let owner = sessionStorage.getItem("graft_owner");
  if (!owner) {
    owner = "web-" + Math.random().toString(36).slice(2, 10);
    sessionStorage.setItem("graft_owner", owner);
  }
  function headers(extra) {
    const h = Object.assign({"X-Graft-Owner": owner}, extra || {});
    if (token) h["Authorization"] = "Bearer " + token;
    return h;
  }
  async function api(path, options) {
    options = options || {};
    const init = {method: options.method || "GET", headers: headers()};
    if (options.body !== undefined) {
      init.body = JSON.stringify(options.body);
      init.headers["Content-Type"] = "application/json";
    }
    const response = await fetch(path, init);
    const text = await response.text();
    let data = null;
    try { data = text ? JSON.parse(text) : null; } catch (e) { data = text; }
    if (!response.ok) {
      const detail = data && data.detail ? (typeof data.detail === "string" ? data.detail : JSON.stringify(data.detail)) : text;
      throw new Error(response.status + ": " + detail);
    }
    return data;
  }
  function withToken(path) {
    if (!token) return path;
    return path + (path.includes("?") ? "&" : "?") + "token=" + encodeURIComponent(token);
  }
  function socket(path) {
    const proto = location.protocol === "https:" ? "wss://" : "ws://";
    return new WebSocket(proto + location.host + withToken(path));
  }
  function show(el, message, isError) {
    el.textContent = message;
    el.className = isError ? "message error" : "message";
  }
  return {api, headers, socket, withToken, owner, show};
})();
