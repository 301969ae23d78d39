"""Where a one-process lockstep tick's time goes, by part: a sampling profile of the loop.

Runs `teleop sim --one-process`'s loop (``deploy.lockstep.run_lockstep(split=False)``)
under pyinstrument (a sampling profiler: little distortion of cheap Python calls) and
sums each frame's self time into the part its code belongs to: Pinocchio, numpy, the
differentiators, the controllers' and stations' Python arithmetic, the devices and the
operator, safety checks, the playout buffer, the links, encode/decode and logging.
Pinocchio's functions are C++ behind Boost.Python, invisible to a Python profiler: for
the profile each one the stations call is wrapped in a one-line Python function
attributed to it (the wrapper's call costs a few per cent of the call it wraps).
numpy's operators on arrays (``a + b``) are not calls either: their time is their
caller's own (before issue 19 most of "arm.py" was such numpy arithmetic).
The shares are scaled to the tick measured without the profiler, printed first.

Falls back to cProfile (own times; its per-call cost inflates the Python parts) where
pyinstrument is not installed (`pip install pyinstrument`: a tool, not a dependency).

    .venv/bin/python benchmarks/tick_profile.py [--scenario paper-td0] [--duration 10] [--top 25]
"""

from __future__ import annotations

import argparse
import sys
import types
from pathlib import Path

import _bench  # noqa: F401  (the project on sys.path)

_PIN_FILE = "<pinocchio>"

# (part, predicate on (file, function name)); the first that matches wins.
_PARTS = (
    ("Pinocchio", lambda f, n: f == _PIN_FILE or "pinocchio" in f),
    ("numpy", lambda f, n: "numpy" in f or "numpy" in n or "ndarray" in n),
    ("differentiator", lambda f, n: f.endswith("common/differentiator.py")),
    ("safety (guard, watchdog)", lambda f, n: f.endswith("common/safety.py")),
    ("playout buffer", lambda f, n: f.endswith("common/playout.py")),
    ("link (channel)", lambda f, n: "/channel/" in f or "heap" in n),
    # the messages' dataclass __init__ is compiled from a string: "<string>"
    (
        "messages (codec, construction)",
        lambda f, n: f.endswith("common/messages.py") or "msgpack" in f or f == "<string>",
    ),
    (
        "logging (CycleLog, Side)",
        lambda f, n: f.endswith(("common/telemetry.py", "common/side.py")),
    ),
    ("arm.py (Python, numpy operators)", lambda f, n: f.endswith("common/arm.py")),
    ("vec3", lambda f, n: f.endswith("common/vec3.py")),
    ("controllers", lambda f, n: f.endswith("/controller.py")),
    ("stations", lambda f, n: f.endswith("/station.py")),
    (
        "devices, operator, nodes",
        lambda f, n: f.endswith(
            (
                "/node.py",
                "phantom.py",
                "catalyst.py",
                "operator.py",
                "environment.py",
                "interval.py",
            )
        ),
    ),
)


def _part(file: str, name: str) -> str:
    for part, match in _PARTS:
        if match(file, name):
            return part
    return "other (builtins, loop)"


def _is_boost_function(obj: object) -> bool:
    return type(obj).__name__ == "function" and "Boost" in type(obj).__module__


def _expose_pinocchio() -> None:
    """Wrap every Pinocchio function the stations call in a Python frame of its own.

    Both ``pin.NAME`` (through ``common.arm.pin``) and the names modules bound once
    (``_aba = pin.aba``) are replaced.
    """
    import pinocchio as pin

    import common.arm as arm

    proxy = types.SimpleNamespace()
    for name in dir(pin):
        obj = getattr(pin, name)
        if _is_boost_function(obj):
            ns: dict = {"_f": obj}
            exec(compile(f"def {name}(*a):\n    return _f(*a)\n", _PIN_FILE, "exec"), ns)
            obj = ns[name]
        setattr(proxy, name, obj)
    arm.pin = proxy  # type: ignore[attr-defined]
    ours = ("common.", "master_station.", "slave_station.")
    for mod in list(sys.modules.values()):
        if getattr(mod, "__name__", "").startswith(ours):
            for attr, val in list(vars(mod).items()):
                if _is_boost_function(val) and hasattr(proxy, val.__name__):
                    setattr(mod, attr, getattr(proxy, val.__name__))


def _self_times_pyinstrument(run) -> dict[tuple[str, str], float]:
    from pyinstrument import Profiler

    profiler = Profiler(interval=0.0001)
    profiler.start()
    run()
    session = profiler.stop()
    out: dict[tuple[str, str], float] = {}
    stack = [session.root_frame()]
    while stack:
        frame = stack.pop()
        children = frame.children
        own = frame.time - sum(c.time for c in children)
        if frame.is_synthetic_leaf:  # "[self]" frames: the parent's own time
            key = (frame.parent.file_path or "", frame.parent.function or "")
        else:
            key = (frame.file_path or "", frame.function or "")
        out[key] = out.get(key, 0.0) + own
        stack.extend(children)
    return out


def _self_times_cprofile(run) -> dict[tuple[str, str], float]:
    import cProfile
    import pstats

    profiler = cProfile.Profile()
    profiler.enable()
    run()
    profiler.disable()
    stats = pstats.Stats(profiler).stats  # type: ignore[attr-defined]
    return {(file, name): tottime for (file, _l, name), (_c, _n, tottime, _t, _x) in stats.items()}


def main() -> None:
    """Profile and print the breakdown."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="paper-td0")
    parser.add_argument("--duration", type=float, default=10.0, help="simulated s")
    parser.add_argument("--top", type=int, default=25, help="functions listed by self time")
    parser.add_argument("--cprofile", action="store_true", help="cProfile even with pyinstrument")
    args = parser.parse_args()

    from deploy.lockstep import run_lockstep
    from deploy.scenarios import resolve, with_overrides

    config = with_overrides(resolve(args.scenario), duration_s=args.duration)

    def one_process():
        return run_lockstep(config, split=False)

    plain = min((one_process() for _ in range(2)), key=lambda r: r.wall_s)
    ticks = plain.cycles
    tick_us = plain.wall_s / ticks * 1e6

    _expose_pinocchio()
    wrapped = one_process()
    try:
        if args.cprofile:
            raise ImportError
        import pyinstrument  # noqa: F401

        tool, times = "pyinstrument", _self_times_pyinstrument(one_process)
    except ImportError:
        tool, times = "cProfile", _self_times_cprofile(one_process)
    # Only the loop: start-up (model building, buffers) and the tables are not a tick.
    loop_keys = {k for k in times if k[1] in ("_run_single", "run_lockstep", "_grid", "_links")}
    for k in loop_keys:
        times.pop(k, None)

    parts: dict[str, float] = {}
    for (file, name), s in times.items():
        part = _part(file, name)
        parts[part] = parts.get(part, 0.0) + s
    total = sum(parts.values())
    print(
        f"{args.scenario}, {ticks} ticks: {tick_us:.1f} us a tick (best of 2, no profiler); "
        f"{wrapped.wall_s / ticks * 1e6:.1f} us with Pinocchio wrapped; "
        f"{tool} shares:"
    )
    print(f"{'part':<34} {'us/tick':>8} {'share':>6}")
    for part, s in sorted(parts.items(), key=lambda kv: -kv[1]):
        print(f"{part:<34} {s / total * tick_us:>8.1f} {s / total:>6.1%}")
    print(f"\n{'us/tick':>8}  function (self time)  [part]")
    rows = sorted(
        ((s, f"{Path(f).name}:{n}", _part(f, n)) for (f, n), s in times.items()), reverse=True
    )
    for s, name, part in rows[: args.top]:
        print(f"{s / total * tick_us:>8.2f}  {name}  [{part}]")


if __name__ == "__main__":
    main()
