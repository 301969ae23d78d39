"""The headless-browser driver of the tests: it lives with the benchmarks, in
``benchmarks/_browser.py``, so that the live-viewer benchmark needs nothing of tests/."""

from benchmarks._browser import (
    Browser,
    BrowserError,
    ChromiumCpu,
    find_chromium,
    lags_s,
    viewer_state,
    watch_demo,
)

__all__ = [
    "Browser",
    "BrowserError",
    "ChromiumCpu",
    "find_chromium",
    "lags_s",
    "viewer_state",
    "watch_demo",
]
