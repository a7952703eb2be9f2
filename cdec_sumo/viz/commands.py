"""`cdec-sumo view PATH.rrd`: open a recording in the Rerun viewer, or say how to open it.

Where a display exists (``DISPLAY`` / ``WAYLAND_DISPLAY``, macOS, Windows) the native viewer
starts on the file; elsewhere (a server over ssh, a container) the command prints how to open
it: ``rerun PATH.rrd`` on a machine with a display, or ``rerun --serve-web`` bound to
127.0.0.1 here and a browser through an ssh tunnel. ``--web`` serves the web viewer here
directly. A missing or unreadable file is an :class:`~cdec_sumo.errors.InputError`.
Imports rerun only to check the file.
"""

from __future__ import annotations

import argparse
import os
import shlex
import subprocess
import sys
from pathlib import Path

WEB_PORT, GRPC_PORT = 9090, 9876


def add_view_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", metavar="PATH.rrd", help="a recording written with --rerun")
    p.add_argument("--web", action="store_true",
                   help=f"serve the web viewer on 127.0.0.1:{WEB_PORT} instead of opening a window")


def has_display() -> bool:
    """Whether a native viewer window can open here."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def rerun_command(*args: str) -> list[str]:
    """The Rerun CLI of this environment (the one the SDK ships)."""
    return [sys.executable, "-m", "rerun", *args]


def serve_web_args(path: Path) -> list[str]:
    return ["--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(WEB_PORT), "--port", str(GRPC_PORT),
            str(path)]


def how_to_open(path: Path) -> str:
    """What to do without a display."""
    q = shlex.quote(str(path))
    return "\n".join([
        f"no display here; to look at {path}:",
        f"  on a machine with a display:  rerun {q}",
        f"  or serve the web viewer here: rerun --serve-web --bind 127.0.0.1 {q}   (or: cdec-sumo view --web {q})",
        f"    then open http://127.0.0.1:{WEB_PORT} in a browser; from another machine tunnel both ports first:",
        f"    ssh -L {WEB_PORT}:127.0.0.1:{WEB_PORT} -L {GRPC_PORT}:127.0.0.1:{GRPC_PORT} <this host>",
    ])


def run_view(args) -> int:
    from .readback import open_reader

    path = Path(args.recording)
    open_reader(path)  # a missing or broken file stops here, as one line
    if args.web:
        print(f"serving {path} at http://127.0.0.1:{WEB_PORT} (Ctrl-C stops)", flush=True)
        return subprocess.call(rerun_command(*serve_web_args(path)))
    if not has_display():
        print(how_to_open(path))
        return 0
    return subprocess.call(rerun_command(str(path)))


__all__ = ["add_view_args", "run_view", "has_display", "how_to_open"]
