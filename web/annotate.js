// Mask annotator: paint regions per view on episode frames (brush, box, erase), preview them patch-aligned,
// copy them forward, and save: the server writes them into the episode log and the live run's replay.
"use strict";
const $ = (id) => document.getElementById(id);
const COLOURS = [[230, 60, 40], [40, 150, 240], [60, 200, 80], [240, 200, 30], [160, 70, 200], [0, 180, 180]];
const DISPLAY = 384;  // px each view is drawn at
const ann = {run: null, kind: "demos", name: null, info: null, loaded: {}, edits: {}, t: 0, region: 0, images: {}};

function tool() { return document.querySelector("input[name=tool]:checked").value; }
function size() { return ann.info.image_size; }

async function loadRuns() {
  const params = new URLSearchParams(location.search);
  const runs = await GRAFT.api("/api/runs");
  for (const r of runs) $("run").add(new Option(r.name, r.name));
  if (params.get("run")) $("run").value = params.get("run");
  else if (runs.length) $("run").value = runs[runs.length - 1].name;
  if (params.get("kind")) $("kind").value = params.get("kind");
  await loadEpisodes(params.get("episode"));
}

async function loadEpisodes(wanted) {
  ann.run = $("run").value; ann.kind = $("kind").value;
  $("episode").replaceChildren();
  if (!ann.run) return;
  const data = await GRAFT.api(`/api/runs/${encodeURIComponent(ann.run)}/${ann.kind}`);
  for (const e of data.episodes) $("episode").add(new Option(`${e.name} (${e.length} steps, ${e.proposal_frames} masked)`, e.name));
  if (wanted) $("episode").value = wanted;
  if (data.episodes.length) await loadEpisode();
}

function base() { return `/api/runs/${encodeURIComponent(ann.run)}/${ann.kind}/${encodeURIComponent(ann.name)}`; }

async function loadEpisode() {
  ann.name = $("episode").value;
  ann.info = await GRAFT.api(base());
  const props = await GRAFT.api(base() + "/proposals");
  ann.loaded = props.frames; ann.revision = props.revision; ann.edits = {}; ann.images = {};
  $("frame").max = ann.info.frames - 1;
  $("regions").replaceChildren();
  for (let k = 0; k < ann.info.max_proposals; k++) {
    const c = COLOURS[k % COLOURS.length];
    const label = $("regions").appendChild(document.createElement("label"));
    const radio = label.appendChild(document.createElement("input"));
    Object.assign(radio, { type: "radio", name: "region", value: String(k), checked: k === 0 });
    const swatch = label.appendChild(document.createElement("span"));
    swatch.className = "swatch";
    swatch.style.background = `rgb(${c})`;
    label.append(` ${k}`);
  }
  document.querySelectorAll("input[name=region]").forEach((el) => el.onchange = () => { ann.region = +el.value; });
  $("views").replaceChildren();
  for (const view of ann.info.views) {
    // View names come from the episode log: set as text and attributes, never parsed as markup.
    const box = $("views").appendChild(document.createElement("div"));
    box.appendChild(document.createElement("div")).textContent = view;
    const canvas = box.appendChild(document.createElement("canvas"));
    Object.assign(canvas, { id: `canvas-${view}`, width: DISPLAY, height: DISPLAY });
    wireCanvas(view);
  }
  await setFrame(0);
  GRAFT.show($("msg"), `${ann.info.views.length} views, ${ann.info.max_proposals} regions each, ` +
    `${ann.info.grid}×${ann.info.grid} patches of ${ann.info.patch_size} px; ${Object.keys(ann.loaded).length} frames masked`);
}

// Pixel masks of frame t: [view][region] Uint8Array(S*S); loaded patch masks are expanded to their patches.
function pixels(t, create) {
  if (ann.edits[t]) return ann.edits[t];
  const S = size(), g = ann.info.grid, ps = ann.info.patch_size, V = ann.info.views.length, K = ann.info.max_proposals;
  const out = [];
  for (let v = 0; v < V; v++) {
    out.push([]);
    for (let k = 0; k < K; k++) {
      const m = new Uint8Array(S * S);
      const src = ann.loaded[t];
      if (src && src.valid[v][k]) {
        for (let p = 0; p < g * g; p++) {
          if (src.masks[v][k][p] <= 0) continue;
          const r0 = Math.floor(p / g) * ps, c0 = (p % g) * ps;
          for (let r = r0; r < r0 + ps; r++) m.fill(1, r * S + c0, r * S + c0 + ps);
        }
      }
      out[v].push(m);
    }
  }
  if (create) ann.edits[t] = out;
  return out;
}

function coverage(mask) {
  const S = size(), g = ann.info.grid, ps = ann.info.patch_size, cov = new Array(g * g).fill(0);
  for (let r = 0; r < S; r++) for (let c = 0; c < S; c++) if (mask[r * S + c]) cov[Math.floor(r / ps) * g + Math.floor(c / ps)] += 1;
  return cov.map((x) => +(x / (ps * ps)).toFixed(4));
}

async function frameImage(t, view) {
  const key = t + "/" + view;
  if (!ann.images[key]) {
    ann.images[key] = new Promise((resolve) => {
      const img = new Image();
      img.onload = () => resolve(img);
      img.src = GRAFT.withToken(`${base()}/frames/${t}/${encodeURIComponent(view)}.png`);
    });
  }
  return ann.images[key];
}

async function setFrame(t) {
  ann.t = Math.max(0, Math.min(ann.info.frames - 1, t));
  $("frame").value = ann.t;
  const h = ann.info.interventions[ann.t];
  $("frame-label").textContent = `frame ${ann.t} / ${ann.info.frames - 1}` + (h ? " (h = 1)" : "") +
    (ann.edits[ann.t] ? " · edited" : (ann.loaded[ann.t] ? " · saved masks" : ""));
  await Promise.all(ann.info.views.map((view) => draw(view)));
}

async function draw(view) {
  const canvas = $("canvas-" + view), ctx = canvas.getContext("2d");
  const v = ann.info.views.indexOf(view), S = size(), scale = DISPLAY / S;
  ctx.imageSmoothingEnabled = false;
  ctx.drawImage(await frameImage(ann.t, view), 0, 0, DISPLAY, DISPLAY);
  const masks = pixels(ann.t, false)[v];
  const g = ann.info.grid, ps = ann.info.patch_size;
  masks.forEach((mask, k) => {
    const c = COLOURS[k % COLOURS.length];
    if ($("patches").checked) {
      coverage(mask).forEach((cov, p) => {
        if (cov <= 0) return;
        ctx.fillStyle = `rgba(${c},${0.15 + 0.45 * cov})`;
        ctx.fillRect((p % g) * ps * scale, Math.floor(p / g) * ps * scale, ps * scale, ps * scale);
        ctx.strokeStyle = `rgba(${c},0.9)`;
        ctx.strokeRect((p % g) * ps * scale + 0.5, Math.floor(p / g) * ps * scale + 0.5, ps * scale - 1, ps * scale - 1);
      });
    }
    ctx.fillStyle = `rgba(${c},0.45)`;
    for (let r = 0; r < S; r++) for (let col = 0; col < S; col++) if (mask[r * S + col]) ctx.fillRect(col * scale, r * scale, scale, scale);
  });
}

function wireCanvas(view) {
  const canvas = $("canvas-" + view);
  let down = null;
  const at = (ev) => {
    const rect = canvas.getBoundingClientRect(), S = size();
    return [Math.floor((ev.clientY - rect.top) / rect.height * S), Math.floor((ev.clientX - rect.left) / rect.width * S)];
  };
  const paint = (r, c, value) => {
    const S = size(), rad = Math.max(0, +$("brush").value * S / DISPLAY * 2), v = ann.info.views.indexOf(view);
    const mask = pixels(ann.t, true)[v][ann.region];
    for (let y = Math.floor(r - rad); y <= r + rad; y++) for (let x = Math.floor(c - rad); x <= c + rad; x++) {
      if (y < 0 || x < 0 || y >= S || x >= S || (y - r) ** 2 + (x - c) ** 2 > rad * rad + 0.5) continue;
      mask[y * S + x] = value;
    }
  };
  canvas.onmousedown = (ev) => {
    down = at(ev);
    if (tool() !== "box") { paint(down[0], down[1], tool() === "erase" ? 0 : 1); draw(view); }
  };
  canvas.onmousemove = (ev) => {
    if (!down || tool() === "box") return;
    const [r, c] = at(ev); paint(r, c, tool() === "erase" ? 0 : 1); draw(view);
  };
  canvas.onmouseup = (ev) => {
    if (down && tool() === "box") {
      const [r1, c1] = at(ev), S = size(), v = ann.info.views.indexOf(view);
      const mask = pixels(ann.t, true)[v][ann.region];
      for (let y = Math.max(0, Math.min(down[0], r1)); y <= Math.min(S - 1, Math.max(down[0], r1)); y++)
        for (let x = Math.max(0, Math.min(down[1], c1)); x <= Math.min(S - 1, Math.max(down[1], c1)); x++) mask[y * S + x] = 1;
    }
    down = null; setFrame(ann.t);
  };
  canvas.onmouseleave = () => { down = null; };
}

function copyForward() {
  const src = pixels(ann.t, false), n = +$("copy-n").value;
  let copied = 0;
  for (let t = ann.t + 1; t <= Math.min(ann.info.frames - 1, ann.t + n); t++) {
    ann.edits[t] = src.map((regions) => regions.map((m) => new Uint8Array(m)));
    copied++;
  }
  GRAFT.show($("msg"), `copied frame ${ann.t}'s regions to ${copied} following frames (not saved yet)`);
}

async function save() {
  const frames = {};
  const ts = new Set([...Object.keys(ann.loaded), ...Object.keys(ann.edits)].map(Number));
  for (const t of ts) {
    if (!ann.edits[t]) { frames[t] = ann.loaded[t]; continue; }
    const masks = ann.edits[t].map((regions) => regions.map(coverage));
    const valid = masks.map((regions) => regions.map((cov) => cov.some((x) => x > 0)));
    if (valid.some((row) => row.some(Boolean))) frames[t] = {masks: masks, valid: valid};
  }
  try {
    // The revision this edit started from: a save by someone else since then is refused (409), not overwritten.
    const out = await GRAFT.api(base() + "/proposals", {method: "PUT", body: {frames: frames, revision: ann.revision}});
    GRAFT.show($("msg"), `saved ${out.saved_frames.length} frames` +
      (out.live ? `; ${out.replay_frames_updated} replay frames updated, the learner's grounding update uses them now` : " (run not live)"));
    const props = await GRAFT.api(base() + "/proposals");
    ann.loaded = props.frames; ann.revision = props.revision; ann.edits = {};
    await setFrame(ann.t);
  } catch (err) {
    GRAFT.show($("msg"), err.message, true);
  }
}

$("run").onchange = () => loadEpisodes(null);
$("kind").onchange = () => loadEpisodes(null);
$("episode").onchange = loadEpisode;
$("frame").oninput = () => setFrame(+$("frame").value);
$("prev").onclick = () => setFrame(ann.t - 1);
$("next").onclick = () => setFrame(ann.t + 1);
$("patches").onchange = () => setFrame(ann.t);
$("copy").onclick = copyForward;
$("save").onclick = save;
$("clear").onclick = () => { pixels(ann.t, true).forEach((regions) => regions[ann.region].fill(0)); setFrame(ann.t); };
document.addEventListener("keydown", (ev) => {
  if (ev.key === "ArrowRight") setFrame(ann.t + 1);
  if (ev.key === "ArrowLeft") setFrame(ann.t - 1);
});
loadRuns().catch((err) => GRAFT.show($("msg"), err.message, true));
