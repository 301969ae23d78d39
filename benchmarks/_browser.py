"""Headless Chromium, driven over the DevTools protocol: what a person sees in the viewer.

A helper of the benchmarks (not a benchmark itself), used by the live-viewer benchmark,
the browser test (through ``tests.tools.browser``) and the README screenshot. Chromium
(the Debian package ``chromium``; ``CHROMIUM`` overrides the binary) is started with
``--remote-debugging-pipe``: the protocol runs over two inherited pipes (NUL-terminated
JSON), so nothing listens on a port and no WebSocket client is needed.

:class:`Browser` opens one page; :meth:`Browser.evaluate` runs JavaScript in it and
:meth:`Browser.screenshot` saves a PNG. :meth:`Browser.viewer_handle` captures the rerun
web viewer's ``WebHandle`` (the page keeps it in a closure; its panic check calls
``has_panicked`` on it every second), so that :meth:`viewer_bytes` reads the viewer's own
state: :func:`viewer_state` decodes the layout it shows and how far its data reaches from
``viewer_state`` (a small message, cheap to ask for twice a second: ``save_recording``
would serialise every row the page holds, on the page's one thread).

:class:`ChromiumCpu` reads what Chromium's processes spend (``/proc``): the viewer's own
cost, for the benchmark.
"""

from __future__ import annotations

import base64
import json
import os
import re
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
    return (
        os.environ.get("CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
    )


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
            [
                exe,
                "--headless=new",
                "--no-sandbox",
                "--remote-debugging-pipe",
                "--use-angle=swiftshader",
                "--enable-unsafe-swiftshader",
                "--no-first-run",
                "--no-default-browser-check",
                f"--user-data-dir={self.profile}",
                # A person's tab in front: no throttled timers or frames for the page.
                "--disable-background-timer-throttling",
                "--disable-renderer-backgrounding",
                "--disable-backgrounding-occluded-windows",
                f"--window-size={width},{height}",
                "about:blank",
            ],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            pass_fds=(3, 4),
            preexec_fn=lambda: _dup_to(to_child_r, from_child_w),
        )
        os.close(to_child_r)
        os.close(from_child_w)
        self._next_id = 0
        self._buf = b""
        self.session: str | None = None
        self.width, self.height = width, height

    # ------------------------------------------------------------------ protocol

    def call(
        self,
        method: str,
        params: dict[str, Any] | None = None,
        timeout_s: float = 30.0,
        session: bool = True,
    ) -> dict[str, Any]:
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
        att = self.call(
            "Target.attachToTarget",
            {"targetId": target["targetId"], "flatten": True},
            session=False,
        )
        self.session = att["sessionId"]
        self.call("Page.enable")
        self.call("Page.bringToFront")
        self.call("Emulation.setFocusEmulationEnabled", {"enabled": True})
        self.call(
            "Emulation.setDeviceMetricsOverride",
            {"width": self.width, "height": self.height, "deviceScaleFactor": 1, "mobile": False},
        )
        self.call("Page.navigate", {"url": url})
        return self

    def evaluate(self, expression: str, timeout_s: float = 30.0) -> Any:
        """Run JavaScript in the page; its value (promises awaited)."""
        r = self.call(
            "Runtime.evaluate",
            {"expression": expression, "returnByValue": True, "awaitPromise": True},
            timeout_s=timeout_s,
        )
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
        """A bytes-returning method of the viewer's handle (``viewer_state``: a protobuf;
        ``save_blueprint``, ``save_recording``: .rrd bytes)."""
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


def _proto_fields(buf: bytes) -> Iterator[tuple[int, int | bytes]]:
    """The varint and length-delimited fields of one protobuf message, raw: ``(number,
    int or bytes)`` (fixed-width ones are skipped). Enough to read the viewer's state,
    no schema needed."""
    i = 0
    while i < len(buf):
        key, i = _varint(buf, i)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, i = _varint(buf, i)
            yield number, value
        elif wire == 2:
            n, i = _varint(buf, i)
            yield number, buf[i : i + n]
            i += n
        elif wire in (1, 5):
            i += 8 if wire == 1 else 4
        else:
            raise ValueError(f"protobuf wire type {wire} not expected in the viewer state")
        if i > len(buf):
            raise ValueError("a truncated protobuf message")


def _varint(buf: bytes, i: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        if i >= len(buf):
            raise ValueError("a truncated protobuf message")
        byte = buf[i]
        i += 1
        value |= (byte & 0x7F) << shift
        shift += 7
        if byte < 0x80:
            return value, i


def _messages(buf: bytes, number: int) -> Iterator[bytes]:
    """The length-delimited fields ``number`` of a message."""
    return (v for n, v in _proto_fields(buf) if n == number and isinstance(v, bytes))


def viewer_state(state: bytes, timeline: str = "sim_time") -> tuple[list[str], float | None]:
    """From the viewer's ``viewer_state`` (a small protobuf: no data, so cheap to ask for
    twice a second): the titles of the views it shows, and the end of ``timeline``'s range
    in the recording it shows (s), None before it holds any.

    Read by field number (rerun 0.41's ``ViewerState``): 5 the views (3 the title); 3 the
    active recording, whose 2 are its timelines (1 the name's message, 3 the range:
    2 its end, ns). Raises ValueError on a message it cannot parse.
    """
    views = [title.decode() for view in _messages(state, 5) for title in _messages(view, 3)]
    newest = None
    for recording in _messages(state, 3):
        for tl in _messages(recording, 2):
            names = [n for name in _messages(tl, 1) for n in _messages(name, 1)]
            if names != [timeline.encode()]:
                continue
            for rng in _messages(tl, 3):
                for n, end in _proto_fields(rng):
                    if n == 2 and isinstance(end, int):
                        end -= (1 << 64) if end >= 1 << 63 else 0  # int64 on the wire
                        newest = end * 1e-9
    return views, newest


# ---------------------------------------------------------------------- a demo, watched


START_ALLOWANCE_S = 60.0
"""How long :func:`watch_demo` allows a demo beyond its duration before the run is over
(the processes' start-up and handshake, the run's writing)."""


def watch_demo(
    out: Path,
    duration_s: float,
    every_s: float = 0.5,
    screenshot: Path | None = None,
    extra: list[str] | None = None,
    catch_up_s: float = 30.0,
    fps: bool = False,
    catch_up_max_s: float = 300.0,
) -> dict[str, Any]:
    """Run ``teleop demo --viewer web`` into ``out``, watch it in headless Chromium.

    Every ``every_s`` it reads, from the viewer itself (:func:`viewer_state`), the layout it
    shows (view titles) and how far its data reaches in sim time, stamped on
    ``perf_counter_ns`` (the grid's clock: CLOCK_MONOTONIC, one host), through the run and
    then, once the run is written, until the viewer holds the run's last sample: for as
    long as its newest keeps advancing (a slow viewer on a busy host takes its time), up
    to ``catch_up_max_s``, giving up once it has not advanced for ``catch_up_s``. The
    viewer answers only between its frames: a read it leaves unanswered for 2 s is
    counted in ``busy``, not sampled.

    Returns ``samples`` ``[(t_ns, views, newest_s)]``, ``opened_ns`` (when the page was
    opened), ``viewer_start_s`` (from then to the viewer's start), the demo's ``exit``
    code and ``stderr``, ``cpu`` (the share of a core each kind of Chromium process used
    from the page's opening to the run's end: :class:`ChromiumCpu`) and, with ``fps``,
    the page's frames in the second after each sample (``fps``: that costs a second per
    sample). The viewer's lag at each sample is :func:`lags_s`, from the stations' grid
    origin once they wrote it.
    """
    demo, url, lines = _start_demo(out, duration_s, extra, catch_up_max_s)
    written = _pump(demo, lines)
    try:
        with Browser() as b:
            opened_ns = time.perf_counter_ns()
            meter = ChromiumCpu(b.proc.pid)
            b.open(url).viewer_handle()
            started_s = (time.perf_counter_ns() - opened_ns) * 1e-9
            got = _watch(
                b, demo, written, meter, duration_s, every_s, fps, catch_up_s, catch_up_max_s
            )
            if screenshot is not None:
                b.screenshot(screenshot)
    finally:
        demo.send_signal(2)  # SIGINT: stop lingering (the run is written by then)
        code = demo.wait(60)
    return {
        "samples": got["samples"],
        "opened_ns": opened_ns,
        "viewer_start_s": started_s,
        "cpu": got["cpu"],
        "fps": got["fps"],
        "busy": got["busy"],
        "exit": code,
        "stderr": "".join(lines),
    }


def _start_demo(
    out: Path, duration_s: float, extra: list[str] | None, catch_up_max_s: float
) -> tuple[subprocess.Popen, str, list[str]]:
    """``teleop demo --viewer web`` started into ``out``: the process, its viewer's URL
    and the stderr lines read so far (up to the URL's)."""
    import sys

    cmd = [
        sys.executable,
        "-m",
        "deploy.cli",
        "demo",
        "--duration",
        f"{duration_s:g}",
        "--viewer",
        "web",
        "--linger",
        f"{catch_up_max_s + 60:g}",  # ended by SIGINT once the watch is done
        "--no-figures",
        "--out",
        str(out),
        *(extra or []),
    ]
    root = Path(__file__).resolve().parents[1]
    demo = subprocess.Popen(
        cmd,
        cwd=root,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    lines: list[str] = []
    for line in demo.stderr:  # type: ignore[union-attr]
        lines.append(line)
        if m := re.search(r"web viewer at (\S+)", line):
            return demo, m.group(1), lines
    demo.wait(30)
    raise BrowserError("the demo printed no viewer URL: " + "".join(lines[-5:]))


def _pump(demo: subprocess.Popen, lines: list[str]) -> Any:
    """The rest of the demo's stderr read into ``lines`` by a thread; the event it sets
    once the demo wrote its run and lingers (the run is over)."""
    import threading

    written = threading.Event()

    def pump() -> None:
        for line in demo.stderr:  # type: ignore[union-attr]
            lines.append(line)
            if "still serving the web viewer" in line:
                written.set()

    threading.Thread(target=pump, daemon=True).start()
    return written


def _watch(
    b: Browser,
    demo: subprocess.Popen,
    written: Any,
    meter: ChromiumCpu,
    duration_s: float,
    every_s: float,
    fps: bool,
    catch_up_s: float,
    catch_up_max_s: float,
) -> dict[str, Any]:
    """The viewer sampled every ``every_s`` through the run, then while it catches up
    (:func:`watch_demo`): ``samples``, ``fps``, ``busy`` and Chromium's ``cpu``."""
    samples: list[tuple[int, list[str], float | None]] = []
    frames: list[int] = []
    cpu: dict[str, float] = {}
    busy = 0  # reads the viewer did not answer, painting, for 2 s
    # Through the run (its start waits for the processes' handshake: allow a
    # minute for that), then on while the viewer catches up (the demo lingers).
    give_up = time.monotonic() + duration_s + START_ALLOWANCE_S
    catch_up_until = catch_up_end = None
    advanced = None  # the newest the viewer held at the last advance
    while demo.poll() is None:
        if written.is_set():
            now = time.monotonic()
            if catch_up_until is None:
                cpu = meter.shares()  # from the page's opening to the run's end
                catch_up_until, catch_up_end = now + catch_up_s, now + catch_up_max_s
            newest = samples[-1][2] if samples else None
            if newest is not None and (advanced is None or newest > advanced):
                advanced, catch_up_until = newest, now + catch_up_s
            if now >= min(catch_up_until, catch_up_end):
                break
        elif time.monotonic() > give_up:
            break
        if (got := _sample(b)) is not None:
            samples.append(got)
        else:
            busy += 1
        if fps:
            frames.append(b.evaluate(FRAMES_IN_A_SECOND))
        newest = samples[-1][2] if samples else None
        if newest is not None and newest >= duration_s - 0.05:
            break  # the viewer holds the run's end
        time.sleep(every_s)
    return {"samples": samples, "cpu": cpu or meter.shares(), "fps": frames, "busy": busy}


def _sample(b: Browser, patience_s: float = 2.0) -> tuple[int, list[str], float | None] | None:
    """The viewer's views and newest sim time, stamped when they were read; None if the
    viewer stayed busy painting (it answers only between frames) for ``patience_s``."""
    deadline = time.monotonic() + patience_s
    while True:
        try:
            state = b.viewer_bytes("viewer_state")
        except BrowserError:
            if time.monotonic() > deadline:
                return None
            time.sleep(0.02)
            continue
        t_ns = time.perf_counter_ns()
        views, newest = viewer_state(state)
        return t_ns, views, newest


_TYPE = re.compile(rb"--type=([\w-]+)")


class ChromiumCpu:
    """CPU of a Chromium's processes (``/proc``, Linux), by kind: ``browser``, ``gpu-process``,
    ``renderer``, ``utility``... The counters start at construction."""

    def __init__(self, root_pid: int) -> None:
        self.root = root_pid
        self.t0 = time.monotonic()
        self.start = self._ticks()

    def _ticks(self) -> dict[int, tuple[str, int]]:
        """pid -> (kind, utime + stime in clock ticks), for the root and its descendants."""
        stats: dict[int, list[str]] = {}  # pid -> the fields after "(comm)"
        for entry in Path("/proc").iterdir():
            if entry.name.isdigit():
                try:
                    stats[int(entry.name)] = (entry / "stat").read_text().rsplit(")", 1)[1].split()
                except OSError:
                    continue  # exited
        tree, frontier = {self.root}, [self.root]
        while frontier:
            pid = frontier.pop()
            kids = [c for c, f in stats.items() if int(f[1]) == pid and c not in tree]
            tree.update(kids)
            frontier.extend(kids)
        out: dict[int, tuple[str, int]] = {}
        for pid in tree & stats.keys():
            try:
                cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
            except OSError:
                continue  # exited
            # Chromium rewrites its children's argv into one string: search, not split.
            kind = m.group(1).decode() if (m := _TYPE.search(cmdline)) else "browser"
            out[pid] = (kind, int(stats[pid][11]) + int(stats[pid][12]))
        return out

    def shares(self) -> dict[str, float]:
        """Share of one core each kind used since construction (processes that exited
        before this call are not counted)."""
        hz = os.sysconf("SC_CLK_TCK")
        wall = max(time.monotonic() - self.t0, 1e-9)
        out: dict[str, float] = {}
        for pid, (kind, ticks) in self._ticks().items():
            before = self.start.get(pid, (kind, 0))[1]
            out[kind] = out.get(kind, 0.0) + (ticks - before) / hz / wall
        return out


def lags_s(samples: list[tuple[int, list[str], float | None]], origin_ns: int) -> list[float]:
    """The viewer's lag at each sample: the loops' time then minus the newest it held
    (a sample with no data yet counts the whole run time so far)."""
    out = []
    for t_ns, _, newest in samples:
        now_s = (t_ns - origin_ns) * 1e-9
        if now_s > 0:
            out.append(now_s - (newest if newest is not None else 0.0))
    return out
