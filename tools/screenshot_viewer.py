"""Screenshot a Rerun recording in the web viewer, headless: ``python tools/screenshot_viewer.py REC.rrd OUT.png``.

Serves ``REC.rrd`` with ``rerun --serve-web`` (web viewer and gRPC server bound to 127.0.0.1
on free ports), opens the viewer in headless Chromium rendering WebGL with SwiftShader,
drives it over the DevTools protocol through ``--remote-debugging-pipe`` (file descriptors 3
and 4, so no websocket package is needed), waits until the viewer has loaded and its picture
has settled, saves a PNG and stops both processes. Chromium's own ``--screenshot`` flag would
capture the page before the viewer draws anything.

Exit codes: 0 saved; 1 the viewer did not come up in time or Chromium failed; 2 bad arguments
or no Chromium. Imports the standard library only (Pillow, when installed, to judge whether
the picture has settled on something other than the loading screen).
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import fcntl
import io
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.parse
from pathlib import Path

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--no-first-run", "--no-default-browser-check", "--mute-audio", "--hide-scrollbars",
                  "--ignore-gpu-blocklist", "--enable-webgl")


def find_chromium() -> str | None:
    """The Chromium executable on PATH (``$CHROMIUM`` first), or None."""
    env = os.environ.get("CHROMIUM")
    if env and shutil.which(env):
        return shutil.which(env)
    for name in CHROMIUM_NAMES:
        path = shutil.which(name)
        if path:
            return path
    return None


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for_port(port: int, proc: subprocess.Popen, timeout_s: float) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise RuntimeError(f"the Rerun server exited early (code {proc.returncode})")
        with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), timeout=0.5):
            return
        time.sleep(0.2)
    raise TimeoutError(f"the Rerun server did not listen on 127.0.0.1:{port} within {timeout_s:.0f} s")


def stop(proc: subprocess.Popen | None, group: bool = False, grace_s: float = 5.0) -> None:
    """Terminate a process this tool started (and, with ``group``, the session it leads)."""
    if proc is None or proc.poll() is not None:
        return
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGTERM) if group else proc.terminate()
    try:
        proc.wait(grace_s)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL) if group else proc.kill()
        proc.wait(grace_s)


class DevTools:
    """A minimal DevTools protocol client over Chromium's ``--remote-debugging-pipe``."""

    def __init__(self, chromium: str, user_data_dir: str, width: int, height: int, extra_flags=()):
        to_chrome_r, self._to_chrome = os.pipe()
        self._from_chrome, from_chrome_w = os.pipe()
        # Child-side ends above 9, so that moving them to 3 and 4 cannot clobber one another.
        high = [fcntl.fcntl(fd, fcntl.F_DUPFD_CLOEXEC, 10) for fd in (to_chrome_r, from_chrome_w)]
        for fd in (to_chrome_r, from_chrome_w):
            os.close(fd)
        to_chrome_r, from_chrome_w = high

        # Chromium reads commands on fd 3 and writes replies on fd 4; bash puts the pipe ends there
        # (not sh: dash redirects single-digit fds only).
        wrap = f'exec "$0" "$@" 3<&{to_chrome_r} 4>&{from_chrome_w} {to_chrome_r}<&- {from_chrome_w}>&-'
        args = [chromium, *CHROMIUM_FLAGS, *extra_flags, f"--user-data-dir={user_data_dir}",
                f"--window-size={width},{height}", "--remote-debugging-pipe", "about:blank"]
        self.proc = subprocess.Popen(["bash", "-c", wrap, *args], pass_fds=(to_chrome_r, from_chrome_w),
                                     start_new_session=True, stdin=subprocess.DEVNULL,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        os.close(to_chrome_r)
        os.close(from_chrome_w)
        self._next_id = 0
        self._replies: dict[int, dict] = {}
        self._cond = threading.Condition()
        self._closed = False
        self.stderr_tail: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()
        threading.Thread(target=self._drain_stderr, daemon=True).start()

    def _read(self) -> None:
        buf = b""
        while True:
            try:
                data = os.read(self._from_chrome, 1 << 16)
            except OSError:
                data = b""
            if not data:
                with self._cond:
                    self._closed = True
                    self._cond.notify_all()
                return
            buf += data
            while b"\0" in buf:
                raw, buf = buf.split(b"\0", 1)
                msg = json.loads(raw)
                if "id" in msg:
                    with self._cond:
                        self._replies[msg["id"]] = msg
                        self._cond.notify_all()

    def _drain_stderr(self) -> None:
        for line in io.TextIOWrapper(self.proc.stderr, errors="replace"):
            self.stderr_tail = (self.stderr_tail + [line.rstrip()])[-20:]

    def call(self, method: str, params: dict | None = None, session: str | None = None,
             timeout_s: float = 30.0) -> dict:
        self._next_id += 1
        msg_id = self._next_id
        msg = {"id": msg_id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        os.write(self._to_chrome, json.dumps(msg).encode() + b"\0")
        end = time.monotonic() + timeout_s
        with self._cond:
            while msg_id not in self._replies:
                left = end - time.monotonic()
                if self._closed or left <= 0:
                    tail = " | ".join(self.stderr_tail[-3:])
                    raise RuntimeError(f"Chromium did not answer {method}" + (f": {tail}" if tail else ""))
                self._cond.wait(left)
            reply = self._replies.pop(msg_id)
        if "error" in reply:
            raise RuntimeError(f"{method}: {reply['error'].get('message')}")
        return reply.get("result", {})

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.call("Browser.close", timeout_s=5.0)
        stop(self.proc, group=True)
        for fd in (self._to_chrome, self._from_chrome):
            with contextlib.suppress(OSError):
                os.close(fd)


def _png_stats(png: bytes) -> tuple[int, float] | None:
    """(distinct colours, fraction of pixels unlike the most common one), or None without Pillow."""
    try:
        from PIL import Image
    except ImportError:
        return None
    img = Image.open(io.BytesIO(png)).convert("RGB")
    img = img.resize((max(1, img.width // 4), max(1, img.height // 4)))
    colors = img.getcolors(maxcolors=1 << 20) or []
    if not colors:
        return 0, 0.0
    total = sum(c for c, _ in colors)
    return len(colors), 1.0 - max(c for c, _ in colors) / total


def screenshot(recording: str | Path, out: str | Path, width: int = 1600, height: int = 1000,
               timeout_s: float = 120.0, settle_s: float = 3.0, renderer: str = "webgl",
               log=print) -> Path:
    """Serve ``recording``, screenshot the web viewer into ``out`` (PNG), stop everything."""
    recording, out = Path(recording).resolve(), Path(out)
    chromium = find_chromium()
    if chromium is None:
        raise FileNotFoundError("Chromium not found (install Debian's `chromium`, or set $CHROMIUM)")
    grpc_port, web_port = free_port(), free_port()
    server = browser = None
    with tempfile.TemporaryDirectory(prefix="cdec-sumo-shot-") as tmp:
        env = dict(os.environ, HOME=tmp, XDG_CONFIG_HOME=tmp, XDG_DATA_HOME=tmp, XDG_CACHE_HOME=tmp)
        try:
            server = subprocess.Popen(
                [sys.executable, "-m", "rerun", "--serve-web", "--bind", "127.0.0.1", "--port", str(grpc_port),
                 "--web-viewer-port", str(web_port), "--hide-welcome-screen", str(recording)],
                env=env, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                start_new_session=True)  # `python -m rerun` runs the viewer binary as its child: stop both
            wait_for_port(web_port, server, 30.0)
            wait_for_port(grpc_port, server, 30.0)
            proxy = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
            url = f"http://127.0.0.1:{web_port}/?url={urllib.parse.quote(proxy, safe='')}&renderer={renderer}"
            log(f"viewer: {url}")
            browser = DevTools(chromium, str(Path(tmp) / "chromium"), width, height)
            target = browser.call("Target.createTarget", {"url": "about:blank"})["targetId"]
            session = browser.call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
            browser.call("Page.enable", session=session)
            browser.call("Emulation.setDeviceMetricsOverride",
                         {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False}, session=session)
            browser.call("Page.navigate", {"url": url}, session=session)
            png = _wait_until_drawn(browser, session, timeout_s, settle_s, log)
        finally:
            if browser is not None:
                browser.close()
            stop(server, group=True)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(png)
    return out


def _wait_until_drawn(browser: DevTools, session: str, timeout_s: float, settle_s: float, log) -> bytes:
    """Screenshots until the viewer's canvas is up and two shots ``settle_s`` apart agree."""
    start = time.monotonic()
    end = start + timeout_s
    script = "(() => { const c = document.querySelector('canvas'); return !!(c && c.width > 0 && c.height > 0); })()"
    while time.monotonic() < end:
        got = browser.call("Runtime.evaluate", {"expression": script, "returnByValue": True}, session=session)
        if got.get("result", {}).get("value"):
            break
        time.sleep(0.5)
    else:
        raise TimeoutError("the web viewer's canvas did not appear")
    last = None
    while time.monotonic() < end:
        time.sleep(settle_s)
        png = base64.b64decode(browser.call("Page.captureScreenshot", {"format": "png"}, session=session,
                                            timeout_s=60.0)["data"])
        stats = _png_stats(png)
        busy = stats is not None and stats[1] < 0.05  # still a plain (loading) page
        if png == last and not busy:
            log(f"viewer drawn after {time.monotonic() - start:.0f} s")
            return png
        last = png
    if last is None:
        raise TimeoutError("no screenshot taken")
    log("warning: the picture did not settle before the timeout; saving the last one")
    return last


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("recording", help="a .rrd file")
    p.add_argument("out", help="the PNG to write")
    p.add_argument("--width", type=int, default=1600)
    p.add_argument("--height", type=int, default=1000)
    p.add_argument("--timeout", type=float, default=120.0, help="seconds to wait for the viewer (default 120)")
    p.add_argument("--settle", type=float, default=3.0, help="seconds between screenshots that must agree")
    p.add_argument("--renderer", default="webgl", choices=("webgl", "webgpu"))
    args = p.parse_args(argv)
    if not Path(args.recording).is_file():
        print(f"{args.recording}: recording not found", file=sys.stderr)
        return 2
    try:
        path = screenshot(args.recording, args.out, args.width, args.height, args.timeout, args.settle,
                          args.renderer)
    except FileNotFoundError as err:
        print(f"screenshot_viewer: {err}", file=sys.stderr)
        return 2
    except (RuntimeError, TimeoutError, OSError) as err:
        print(f"screenshot_viewer: {err}", file=sys.stderr)
        return 1
    print(f"saved {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
