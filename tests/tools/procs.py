"""What /proc says of processes, for the tests that watch real ones start and end."""

from __future__ import annotations

from pathlib import Path


def stat(pid: int) -> tuple[int, str, int] | None:
    """Parent pid, state and start time (clock ticks since boot) of ``pid``, or None."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2 :].split()
    return int(fields[1]), fields[0], int(fields[19])


def processes() -> dict[int, tuple[int, str]]:
    """pid -> (parent pid, state) of every process, zombies included."""
    out = {}
    for path in Path("/proc").glob("[0-9]*/stat"):
        got = stat(int(path.parent.name))
        if got is not None:
            out[int(path.parent.name)] = got[:2]
    return out


def descendants(pid: int, live: bool = False) -> set[int]:
    """Processes whose ancestry reaches ``pid`` (``live``: zombies left out)."""
    procs, found, todo = processes(), set(), [pid]
    if live:
        procs = {p: v for p, v in procs.items() if v[1] not in ("Z", "X")}
    while todo:
        parent = todo.pop()
        for child, (ppid, _) in procs.items():
            if ppid == parent and child not in found:
                found.add(child)
                todo.append(child)
    return found
