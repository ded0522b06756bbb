"""A real browser on the viewer: headless Chromium driven by selenium, for tests and benchmarks.

`BrowserPage` opens the viewer's page in headless Chromium (software WebGL, SwiftShader) and
reads what the page holds from viser's own end-to-end hooks (``window.__viserMutable``: the
three.js scene, camera and nodes by name): node names and vertex counts, where a node projects
with the page's camera, the page's text, screenshots; it clicks with real pointer events. A
probe installed on the page records, for each frame, the wall time (ms since the Unix epoch,
the page's clock) of the first animation frame after the one in which the panel's status line
first named it (``Stream: frame <seq>``, updated in the same message batch as the frame's
cloud): by then the frame has been drawn (`drawn_ms`). Frames the page skipped (several
batches applied between two animation frames) are absent.

`browser_available()` says whether Chromium, its driver and selenium are installed (Debian:
``apt-get install chromium chromium-driver``).
"""

from __future__ import annotations

import io
import shutil
import time

import numpy as np

__all__ = ["BrowserPage", "browser_available"]

_BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")

_PROBE = r"""
if (!window.__apj) {
  window.__apj = {drawn: {}, pending: {}, ticks: 0,
                  start: performance.timeOrigin + performance.now()};
  const tick = () => {
    const a = window.__apj; a.ticks++;
    const now = performance.timeOrigin + performance.now();
    for (const k in a.pending) { a.drawn[k] = now; delete a.pending[k]; }
    if (!a.status || !a.status.isConnected) {
      a.status = null;
      for (const el of document.querySelectorAll('p, div')) {
        if (el.childElementCount <= 2 && /^Stream:/.test(el.textContent)) { a.status = el; break; }
      }
    }
    const r = a.status && /^Stream: frame (\d+),/.exec(a.status.textContent);
    if (r && !(r[1] in a.drawn) && !(r[1] in a.pending)) a.pending[r[1]] = now;
    requestAnimationFrame(tick);
  };
  requestAnimationFrame(tick);
}
return true;
"""

_NODES = r"""
const m = window.__viserMutable; if (!m || !m.scene) return null;
const out = {};
for (const name in m.nodeRefFromName) {
  const o = m.nodeRefFromName[name]; if (!o) continue;
  let count = 0, points = 0, segments = 0;
  o.traverse(x => {
    const pos = x.geometry && x.geometry.attributes && x.geometry.attributes.position;
    if (pos) { count += pos.count; if (x.isPoints) points += pos.count; }
    const seg = x.geometry && x.geometry.attributes && x.geometry.attributes.instanceStart;
    if (seg) segments += seg.count;
  });
  let visible = true;
  for (let p = o; p; p = p.parent) if (p.visible === false) visible = false;
  out[name] = {type: o.type, vertices: count, points: points, segments: segments,
               visible: visible};
}
return out;
"""

_PROJECT = r"""
const m = window.__viserMutable; const o = m && m.nodeRefFromName[arguments[0]];
if (!o || !m.camera) return null;
o.updateWorldMatrix(true, false);
const v = o.position.clone().setFromMatrixPosition(o.matrixWorld);
const root = m.nodeRefFromName[""];
const local = v.clone();
if (root) {
  root.updateWorldMatrix(true, false);
  local.applyMatrix4(root.matrixWorld.clone().invert());
}
const p = v.clone().project(m.camera);
const c = document.querySelector('canvas'); const r = c.getBoundingClientRect();
return {px: [(p.x + 1) / 2 * r.width + r.left, (1 - p.y) / 2 * r.height + r.top], ndc_z: p.z,
        world: [local.x, local.y, local.z], canvas: [r.left, r.top, r.width, r.height]};
"""


_PROJECT_POINTS = r"""
const m = window.__viserMutable; if (!m || !m.camera) return null;
const root = m.nodeRefFromName[""]; if (root) root.updateWorldMatrix(true, false);
const c = document.querySelector('canvas'); const r = c.getBoundingClientRect();
const V = m.camera.position.constructor;
return arguments[0].map(q => {
  const v = new V(q[0], q[1], q[2]); if (root) v.applyMatrix4(root.matrixWorld);
  const p = v.project(m.camera);
  return [(p.x + 1) / 2 * r.width + r.left, (1 - p.y) / 2 * r.height + r.top, p.z];
});
"""


def _binary() -> str | None:
    for name in _BROWSERS:
        path = shutil.which(name)
        if path:
            return path
    return None


def browser_available() -> tuple[bool, str]:
    """``(True, "")`` when headless Chromium can be driven here, else ``(False, why)``."""
    try:
        import selenium  # noqa: F401
    except ImportError:
        return False, "selenium is not installed (the 'viewer' extra)"
    try:
        import viser  # noqa: F401
    except ImportError:
        return False, "viser is not installed (the 'viewer' extra)"
    if _binary() is None:
        return False, "no Chromium browser on PATH (apt-get install chromium)"
    if shutil.which("chromedriver") is None:
        return False, "no chromedriver on PATH (apt-get install chromium-driver)"
    return True, ""


class BrowserPage:
    """The viewer's page in headless Chromium (module docs).

    **Arguments:** `url`; `size` ``(width, height)`` of the window in CSS pixels; `timeout`
    (s) to wait for the page's scene.
    """

    def __init__(self, url: str, *, size: tuple[int, int] = (960, 640), timeout: float = 60.0):
        from selenium import webdriver
        from selenium.webdriver.chrome.options import Options
        from selenium.webdriver.chrome.service import Service

        ok, why = browser_available()
        if not ok:
            raise RuntimeError(f"no browser to drive: {why}")
        options = Options()
        options.binary_location = _binary()
        for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage",
                    "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                    "--force-device-scale-factor=1",
                    f"--window-size={size[0]},{size[1]}"):
            options.add_argument(arg)
        options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
        self.driver = webdriver.Chrome(options=options,
                                       service=Service(shutil.which("chromedriver")))
        self.driver.set_script_timeout(timeout)
        self.url = url
        self.open(timeout)

    def open(self, timeout: float = 60.0) -> None:
        """(Re)load the page and wait for its scene; installs the draw probe."""
        self.driver.get(self.url)
        self.wait(lambda: self.driver.execute_script(
            "const m = window.__viserMutable; return !!(m && m.scene && m.camera);"),
            timeout, "the page's three.js scene")
        self.driver.execute_script(_PROBE)

    def wait(self, predicate, timeout: float = 30.0, what: str = "a condition"):
        """Poll `predicate()` every 50 ms until it is truthy (returned) or `TimeoutError`."""
        end = time.perf_counter() + timeout
        while True:
            value = predicate()
            if value:
                return value
            if time.perf_counter() > end:
                raise TimeoutError(f"the page did not show {what} within {timeout} s")
            time.sleep(0.05)

    def nodes(self) -> dict[str, dict]:
        """Every scene node by name: three.js `type`, `vertices` (position attribute entries
        below it), `points` (of those, in point clouds), `segments` (line segments below it)
        and `visible`."""
        return self.driver.execute_script(_NODES) or {}

    def project(self, name: str) -> dict | None:
        """Where node `name`'s origin is: `px` (CSS pixels in the window, with the page's
        camera), `world` (the viewer's world frame, metres), `ndc_z`; None if absent."""
        return self.driver.execute_script(_PROJECT, name)

    def project_points(self, points) -> np.ndarray:
        """Window CSS pixels ``(x, y)`` and NDC depth of world points `(N, 3)` (the viewer's
        world frame, metres) with the page's camera, `(N, 3)`."""
        pts = np.asarray(points, np.float64).reshape(-1, 3).tolist()
        return np.asarray(self.driver.execute_script(_PROJECT_POINTS, pts), np.float64)

    def text(self) -> str:
        """The page's visible text."""
        return self.driver.execute_script("return document.body.innerText;")

    def dismiss_notifications(self) -> int:
        """Close the page's notifications (viser's "software WebGL" warning, stream errors);
        returns how many were open."""
        closed = self.driver.execute_script(
            "const b = document.querySelectorAll('.mantine-Notification-closeButton');"
            "b.forEach(x => x.click()); return b.length;")
        if closed:
            self.wait(lambda: not self.driver.execute_script(
                "return document.querySelectorAll('.mantine-Notification-root').length;"),
                5.0, "the notifications closing")
        return int(closed)

    def screenshot(self, path=None, *, notifications: bool = False) -> np.ndarray:
        """The window as `uint8[H, W, 3]` RGB (also written to `path` as PNG), the page's
        notifications closed first unless `notifications`."""
        from PIL import Image

        if not notifications:
            self.dismiss_notifications()
        png = self.driver.get_screenshot_as_png()
        if path is not None:
            with open(path, "wb") as f:
                f.write(png)
        return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))

    def click(self, x: float, y: float) -> None:
        """A left click at window CSS pixel ``(x, y)`` (real pointer events)."""
        from selenium.webdriver.common.actions.action_builder import ActionBuilder

        actions = ActionBuilder(self.driver)
        actions.pointer_action.move_to_location(int(round(x)), int(round(y))).click()
        actions.perform()

    def drawn_ms(self) -> dict[int, float]:
        """Per frame sequence number, when the page had drawn it (ms since the Unix epoch)."""
        drawn = self.driver.execute_script("return window.__apj ? window.__apj.drawn : {};")
        return {int(k): float(v) for k, v in (drawn or {}).items()}

    def animation_ticks(self) -> tuple[int, float]:
        """Animation frames the probe has seen and the wall time it started (ms)."""
        a = self.driver.execute_script("return window.__apj ? [window.__apj.ticks, "
                                       "window.__apj.start] : [0, 0];")
        return int(a[0]), float(a[1])

    def close(self) -> None:
        """Quit the browser."""
        self.driver.quit()

    def __enter__(self) -> BrowserPage:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
