"""Headless Chromium, driven over the DevTools protocol: what a person sees in the viewer.

Used by the browser test, the live-viewer benchmark and the README screenshot. Chromium
(the Debian package ``chromium``; ``CHROMIUM`` overrides the binary) is started with
``--remote-debugging-pipe``: the protocol runs over two inherited pipes (NUL-terminated
JSON), so nothing listens on a port and no WebSocket client is needed.

:class:`Browser` opens one page; :meth:`Browser.evaluate` runs JavaScript in it and
:meth:`Browser.screenshot` saves a PNG. :meth:`Browser.viewer_handle` captures the rerun
web viewer's ``WebHandle`` (the page keeps it in a closure; its panic check calls
``has_panicked`` on it every second), so that :meth:`save_blueprint` and
:meth:`save_recording` read the viewer's own state: the layout it shows and the data it
holds, as .rrd bytes.
"""

from __future__ import annotations

import base64
import contextlib
import json
import os
import shutil
import subprocess
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any


class BrowserError(RuntimeError):
    """Chromium is missing, did not start, or a DevTools call failed."""


def find_chromium() -> str | None:
    """The Chromium binary (``$CHROMIUM``, then ``chromium`` on the path), or None."""
    return os.environ.get("CHROMIUM") or shutil.which("chromium") or shutil.which(
        "chromium-browser")  # fmt: skip


CAPTURE_HANDLE = """(() => {
  const p = wasm_bindgen.WebHandle.prototype;
  if (!p.__teleop_wrapped) {
    const orig = p.has_panicked;
    p.has_panicked = function () { window.__teleop_handle = this; return orig.call(this); };
    p.__teleop_wrapped = true;
  }
  return !!window.__teleop_handle;
})()"""

TO_BASE64 = """(method) => {
  const bytes = window.__teleop_handle[method]();
  let s = "";
  for (let i = 0; i < bytes.length; i += 0x8000) {
    s += String.fromCharCode.apply(null, bytes.subarray(i, i + 0x8000));
  }
  return btoa(s);
}"""


FRAMES_IN_A_SECOND = """new Promise(done => {
  let n = 0;
  const t0 = performance.now();
  const frame = () => (++n, performance.now() - t0 < 1000 ? requestAnimationFrame(frame) : done(n));
  requestAnimationFrame(frame);
})"""


class Browser:
    """One headless Chromium with one page, over a DevTools pipe. A context manager."""

    def __init__(self, width: int = 1600, height: int = 900, binary: str | None = None) -> None:
        exe = binary or find_chromium()
        if exe is None:
            raise BrowserError("no chromium here (apt-get install chromium, or set CHROMIUM)")
        self.profile = tempfile.mkdtemp(prefix="teleop-chromium-")
        to_child_r, self._to_child = os.pipe()
        self._from_child, from_child_w = os.pipe()
        # The pipe fds must land on 3 and 4 in the child: dup them there before exec.
        self.proc = subprocess.Popen(
            [exe, "--headless=new", "--no-sandbox", "--remote-debugging-pipe",
             "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--no-first-run",
             "--no-default-browser-check", f"--user-data-dir={self.profile}",
             # A person's tab in front: no throttled timers or frames for the page.
             "--disable-background-timer-throttling", "--disable-renderer-backgrounding",
             "--disable-backgrounding-occluded-windows",
             f"--window-size={width},{height}", "about:blank"],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            pass_fds=(3, 4), preexec_fn=lambda: _dup_to(to_child_r, from_child_w),
        )  # fmt: skip
        os.close(to_child_r)
        os.close(from_child_w)
        self._next_id = 0
        self._buf = b""
        self.session: str | None = None
        self.width, self.height = width, height

    # ------------------------------------------------------------------ protocol

    def call(self, method: str, params: dict[str, Any] | None = None,
             timeout_s: float = 30.0, session: bool = True) -> dict[str, Any]:  # fmt: skip
        """One DevTools command; its result (events are skipped)."""
        self._next_id += 1
        msg: dict[str, Any] = {"id": self._next_id, "method": method, "params": params or {}}
        if session and self.session is not None:
            msg["sessionId"] = self.session
        os.write(self._to_child, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + timeout_s
        while True:
            reply = self._read(deadline)
            if reply.get("id") == self._next_id:
                if "error" in reply:
                    raise BrowserError(f"{method}: {reply['error']}")
                return reply.get("result", {})

    def _read(self, deadline: float) -> dict[str, Any]:
        import select

        while b"\0" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([self._from_child], [], [], left)[0]:
                raise BrowserError("no answer from chromium in time")
            chunk = os.read(self._from_child, 1 << 20)
            if not chunk:
                raise BrowserError(f"chromium exited (code {self.proc.poll()})")
            self._buf += chunk
        line, self._buf = self._buf.split(b"\0", 1)
        return json.loads(line)

    # ------------------------------------------------------------------ page

    def open(self, url: str) -> Browser:
        """Open ``url`` in a new page (tab) of the given size, and attach to it."""
        target = self.call("Target.createTarget", {"url": "about:blank"}, session=False)
        att = self.call("Target.attachToTarget",
                        {"targetId": target["targetId"], "flatten": True}, session=False)  # fmt: skip
        self.session = att["sessionId"]
        self.call("Page.enable")
        self.call("Page.bringToFront")
        self.call("Emulation.setFocusEmulationEnabled", {"enabled": True})
        self.call("Emulation.setDeviceMetricsOverride", {"width": self.width,
                  "height": self.height, "deviceScaleFactor": 1, "mobile": False})  # fmt: skip
        self.call("Page.navigate", {"url": url})
        return self

    def evaluate(self, expression: str, timeout_s: float = 30.0) -> Any:
        """Run JavaScript in the page; its value (promises awaited)."""
        r = self.call("Runtime.evaluate", {"expression": expression, "returnByValue": True,
                      "awaitPromise": True}, timeout_s=timeout_s)  # fmt: skip
        if "exceptionDetails" in r:
            d = r["exceptionDetails"]
            exc = d.get("exception", {})
            what = exc.get("description") or exc.get("value") or d
            raise BrowserError(f"javascript: {d.get('text')} {str(what)[:300]}")
        return r["result"].get("value")

    def screenshot(self, path: Path) -> Path:
        """The page as a PNG at ``path``."""
        r = self.call("Page.captureScreenshot", {"format": "png"}, timeout_s=60.0)
        path.write_bytes(base64.b64decode(r["data"]))
        return path

    # ------------------------------------------------------------------ rerun viewer

    def viewer_handle(self, timeout_s: float = 60.0) -> None:
        """Wait for the rerun web viewer to load and capture its ``WebHandle``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                if self.evaluate(f"typeof wasm_bindgen !== 'undefined' && {CAPTURE_HANDLE}"):
                    return
            except BrowserError:
                pass  # wasm_bindgen not defined yet: the bundle is still loading
            time.sleep(0.25)
        raise BrowserError(f"the rerun viewer did not start within {timeout_s:g} s")

    def viewer_bytes(self, method: str) -> bytes:
        """``save_blueprint`` or ``save_recording`` of the viewer: .rrd bytes."""
        b64 = self.evaluate(f"({TO_BASE64})({json.dumps(method)})", timeout_s=120.0)
        return base64.b64decode(b64)

    def close(self) -> None:
        """Close Chromium and remove its profile."""
        try:
            self.call("Browser.close", timeout_s=5.0, session=False)
        except (BrowserError, OSError):
            pass
        try:
            self.proc.wait(5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        for fd in (self._to_child, self._from_child):
            try:
                os.close(fd)
            except OSError:
                pass
        shutil.rmtree(self.profile, ignore_errors=True)

    def __enter__(self) -> Browser:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _dup_to(read_fd: int, write_fd: int) -> None:
    """In the child, before exec: the pipe ends on fds 3 (commands in) and 4 (replies out)."""
    r, w = os.dup(read_fd), os.dup(write_fd)  # off 3 and 4 first, in case they are there
    os.dup2(r, 3)
    os.dup2(w, 4)


# ---------------------------------------------------------------------- what it holds


def blueprint_views(rbl: bytes) -> list[str]:
    """The view titles of a blueprint (``save_blueprint`` bytes)."""
    names: list[str] = []
    with _rrd(rbl) as reader:
        for store in reader.blueprints()[:1]:
            for chunk in reader.stream(store=store):
                batch = chunk.to_record_batch()
                if "ViewBlueprint:display_name" in batch.schema.names:
                    for cell in batch.column("ViewBlueprint:display_name").to_pylist():
                        names.extend(cell or [])
    return names


def newest_time_s(rrd: bytes, timeline: str = "sim_time") -> float | None:
    """The latest ``timeline`` time (s) in a recording (``save_recording`` bytes)."""
    newest = None
    with _rrd(rrd) as reader:
        for chunk in filter(lambda c: not c.is_static, reader.stream()):
            batch = chunk.to_record_batch()
            if timeline not in batch.schema.names or not batch.num_rows:
                continue
            t = batch.column(timeline).cast("int64").to_numpy(zero_copy_only=False).max() * 1e-9
            newest = t if newest is None else max(newest, t)
    return newest


@contextlib.contextmanager
def _rrd(data: bytes) -> Iterator[Any]:
    """rerun's reader over ``data``, in a temporary file removed afterwards."""
    import warnings

    from rerun.chunk import RrdReader

    with tempfile.TemporaryDirectory(prefix="teleop-rrd-") as tmp:
        path = Path(tmp) / "data.rrd"
        path.write_bytes(data)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield RrdReader(str(path))


# ---------------------------------------------------------------------- a demo, watched


def watch_demo(out: Path, duration_s: float, every_s: float = 2.0,
               screenshot: Path | None = None, extra: list[str] | None = None,
               catch_up_s: float = 25.0) -> dict[str, Any]:  # fmt: skip
    """Run ``teleop demo --viewer web`` into ``out``, watch it in headless Chromium.

    Every ``every_s`` it reads, from the viewer itself, the layout it shows (view titles)
    and the newest sim time it holds, stamped on ``perf_counter_ns`` (the grid's clock:
    CLOCK_MONOTONIC, one host), through the run and then, for up to ``catch_up_s``, until
    the viewer holds the run's last sample. Returns ``samples`` ``[(t_ns, views, newest_s)]``, the
    seconds from opening the page to the viewer's start (``viewer_start_s``) and the
    demo's exit code, and the page's frames per second after each sample (``fps``); the
    viewer's lag at each sample is computed by :func:`lags_s` from
    the stations' grid origin, once they wrote it.
    """
    import re
    import sys
    import threading

    cmd = [sys.executable, "-m", "deploy.cli", "demo", "--duration", f"{duration_s:g}",
           "--viewer", "web", "--linger", "30", "--no-figures", "--out", str(out),
           *(extra or [])]  # fmt: skip
    root = Path(__file__).resolve().parents[1]
    demo = subprocess.Popen(cmd, cwd=root, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    url, lines = None, []
    for line in demo.stderr:  # type: ignore[union-attr]
        lines.append(line)
        if m := re.search(r"web viewer at (\S+)", line):
            url = m.group(1)
            break
    if url is None:
        demo.wait(30)
        raise BrowserError("the demo printed no viewer URL: " + "".join(lines[-5:]))
    threading.Thread(target=lambda: lines.extend(demo.stderr), daemon=True).start()  # type: ignore[arg-type]
    samples: list[tuple[int, list[str], float | None]] = []
    fps: list[int] = []
    try:
        with Browser() as b:
            opened_ns = time.perf_counter_ns()
            b.open(url).viewer_handle()
            started_s = (time.perf_counter_ns() - opened_ns) * 1e-9
            # Through the run, then on while the viewer catches up (the demo lingers).
            end = time.monotonic() + duration_s + 3.0 + catch_up_s
            while time.monotonic() < end and demo.poll() is None:
                samples.append(_sample(b))
                fps.append(b.evaluate(FRAMES_IN_A_SECOND))
                newest = samples[-1][2]
                if newest is not None and newest >= duration_s - 0.05:
                    break  # the viewer holds the run's end
                time.sleep(every_s)
            if screenshot is not None:
                b.screenshot(screenshot)
    finally:
        demo.send_signal(2)  # SIGINT: stop lingering (the run is written by then)
        code = demo.wait(60)
    return {"samples": samples, "opened_ns": opened_ns, "viewer_start_s": started_s,
            "fps": fps, "exit": code, "stderr": "".join(lines)}  # fmt: skip


def _sample(b: Browser) -> tuple[int, list[str], float | None]:
    t_ns = time.perf_counter_ns()
    try:
        views = blueprint_views(b.viewer_bytes("save_blueprint"))
    except BrowserError:
        views = []  # no blueprint yet
    try:
        newest = newest_time_s(b.viewer_bytes("save_recording"))
    except (BrowserError, ValueError):
        newest = None  # no recording yet
    return t_ns, views, newest


def lags_s(samples: list[tuple[int, list[str], float | None]], origin_ns: int) -> list[float]:
    """The viewer's lag at each sample: the loops' time then minus the newest it held
    (a sample with no data yet counts the whole run time so far)."""
    out = []
    for t_ns, _, newest in samples:
        now_s = (t_ns - origin_ns) * 1e-9
        if now_s > 0:
            out.append(now_s - (newest if newest is not None else 0.0))
    return out
