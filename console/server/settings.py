"""Where the console listens and how it guards its routes."""

from __future__ import annotations

import ipaddress
import secrets
from dataclasses import dataclass
from pathlib import Path

WEB_DIR = Path(__file__).resolve().parents[2] / "web"
MAX_UPLOAD_BYTES = 8 * 1024 * 1024  # a full episode's masks as JSON stay well under this


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True)
class ServerSettings:
    host: str = "127.0.0.1"
    port: int = 8000
    viser_port: int = 8080
    token: str | None = None  # required on every data and control route when set
    web_dir: Path = WEB_DIR
    max_upload_bytes: int = MAX_UPLOAD_BYTES

    @classmethod
    def for_host(cls, host: str, port: int, viser_port: int, token: str | None = None) -> ServerSettings:
        """Loopback needs no token; any other bind address gets one (given, or generated here)."""
        if not is_loopback(host) and not token:
            token = secrets.token_urlsafe(24)
        return cls(host=host, port=port, viser_port=viser_port, token=token)
