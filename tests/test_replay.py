"""eval.replay: geom poses and meshes, the CLI's bad-input lines, and the served page in headless Chromium
(driven over the DevTools protocol: the screenshot must show the orange robot and the blue reference ghost,
and the robot's pixels must go when the robot is hidden). Skips when `chromium` is absent (.ci/run installs it).
"""

from __future__ import annotations

import base64
import contextlib
import io
import json
import os
import pathlib
import shutil
import subprocess
import time
import urllib.request

import mujoco
import numpy as np
import pytest

from eval import replay, trajectories
from heracles_jax import robot
from heracles_jax.motion import synthetic

CLIP = "squat"
SIZE = (900, 650)
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
BROWSER_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
                 "--enable-unsafe-swiftshader", "--no-first-run", "--no-default-browser-check",
                 "--remote-allow-origins=*", "--remote-debugging-port=0", f"--window-size={SIZE[0]},{SIZE[1]}"]


@pytest.fixture(scope="module")
def results(tmp_path_factory) -> pathlib.Path:
    """An evaluation folder with two recordings in the recorder's format, the reference being the synthetic
    squat: 'iFSQ' is the same motion 0.7 m to the side that stops after two thirds of the clip, 'MLP' is the
    reference itself."""
    out = tmp_path_factory.mktemp("eval")
    ref = next(c for c in synthetic.synthetic_clips() if c.name == CLIP).qpos
    q = ref[: 2 * len(ref) // 3].copy()
    q[:, 1] += 0.7
    folder = out / trajectories.DIRNAME
    entries = []
    for method, qpos in (("iFSQ", q), ("MLP", ref)):
        path = trajectories.save(folder / f"{trajectories.file_stem(method, 'full', CLIP)}.npz", qpos, ref,
                                 np.ones(len(qpos), bool), 50.0, method, "full", CLIP)
        res = dict(method=method, set="full", clip=CLIP, category="squat", trajectory=str(path),
                   simulated=len(qpos), cr=len(qpos) / len(ref), stopped=len(qpos) < len(ref))
        entries.append(trajectories.index_entry(res, len(ref), 50.0))
    trajectories.write_index(folder, entries)
    return out


def test_geom_poses_match_mujoco():
    m = robot.load_mj_model()
    geoms = replay.robot_geoms(m)
    assert len(geoms) == m.ngeom - 1 and 0 not in geoms  # every geom but the floor
    q = next(c for c in synthetic.synthetic_clips() if c.name == CLIP).qpos[::50]
    pos, quat = replay.geom_poses(m, q, geoms)
    d = mujoco.MjData(m)
    d.qpos[:] = q[-1]
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(pos[-1], d.geom_xpos[geoms], atol=1e-5)
    mat = np.zeros(9)
    for k, g in enumerate(geoms):
        mujoco.mju_quat2Mat(mat, quat[-1, k].astype(np.float64))
        np.testing.assert_allclose(mat, d.geom_xmat[g], atol=1e-5)
    with pytest.raises(ValueError, match=r"\(T, 36\)"):
        replay.geom_poses(m, q[:, :30], geoms)


def test_capsule_mesh_faces_outward():
    v, f = replay.capsule_mesh(0.05, 0.1)
    assert np.all(np.abs(v[:, 2]) <= 0.15 + 1e-6) and np.allclose(np.linalg.norm(v[:, :2], axis=1).max(), 0.05)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    n = np.cross(b - a, c - a)
    real = np.linalg.norm(n, axis=1) > 1e-10  # the pole rings give degenerate triangles
    centre = (a + b + c) / 3
    axis = np.zeros_like(centre)
    axis[:, 2] = np.clip(centre[:, 2], -0.1, 0.1)
    assert real.sum() > 100 and np.all(np.einsum("ij,ij->i", n[real], (centre - axis)[real]) > 0)


def test_cli_list_and_bad_input(results, tmp_path, capsys):
    assert replay.main([str(results), "--list"]) == 0
    out = capsys.readouterr().out
    assert CLIP in out and "iFSQ" in out and "yes" in out  # stopped early
    cases = [([str(tmp_path / "nope"), "--clip", CLIP], "results folder not found"),
             ([str(tmp_path), "--clip", CLIP], "index.json not found"),
             ([str(results), "--clip", "walk"], "no recording of clip 'walk' (recorded: squat"),
             ([str(results), "--clip", CLIP, "--method", "VQ-VAE"], "no recording with method 'VQ-VAE' "
              "(recorded method / set: iFSQ / full, MLP / full)"),
             ([str(results)], "--clip NAME is required")]
    for argv, msg in cases:
        with pytest.raises(SystemExit) as e:
            replay.main(argv)
        assert str(e.value).startswith("error: ") and msg in str(e.value), str(e.value)
    (results / "broken").mkdir()
    (results / "broken" / trajectories.DIRNAME).mkdir()
    (results / "broken" / trajectories.DIRNAME / trajectories.INDEX).write_text("{")
    with pytest.raises(SystemExit, match="index.json: not a trajectory index"):
        replay.main([str(results / "broken"), "--list"])


def test_playback_and_rollout_choice(results):
    pytest.importorskip("viser", reason="viser not installed (make install installs the viz extra)")
    view = replay.serve(results, CLIP, host="127.0.0.1", port=0)
    try:
        assert [t.label for t in view.tracks] == ["iFSQ / full", "MLP / full"] and view.slider.max == 499
        view.set_playing(True)
        assert view.play.label == "Pause"
        view.speed.value = 0.5
        for _ in range(10):
            view.tick(0.01)  # 0.25 frame each: the fractional clock must accumulate
        assert view.slider.value == 2
        view.slider.value = 400  # past the end of the iFSQ robot (333 frames): it stays on its last frame
        pos, _ = view.track.robot
        np.testing.assert_allclose(view.robot[0].position, pos[332, 0])
        np.testing.assert_allclose(view.ghost[0].position, view.track.ghost[0][400, 0])
        assert "robot stopped" in view.clock_text.content
        view.tick(0.99 * 100 / 25)  # 99 frames on: still inside; then past the end, loops to 0
        assert view.slider.value == 499
        view.tick(0.1)
        assert view.slider.value == 0
        view.choice.value = "MLP / full"
        assert view.track.entry["method"] == "MLP" and "did not fall" in view.info.content
        view.set_playing(False)
        view.tick(1.0)
        assert view.slider.value == 0 and view.play.label == "Play"
    finally:
        view.close()


# ---------------------------------------------------------------------------------------------------------
# the page in headless Chromium (Chrome DevTools Protocol over a websocket)


class Page:
    """One headless Chromium tab, driven over the DevTools protocol."""

    def __init__(self, ws) -> None:
        self.ws, self._id = ws, 0

    def call(self, method: str, timeout: float = 20.0, **params) -> dict:
        self._id += 1
        self.ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        deadline = time.monotonic() + timeout
        while True:
            msg = json.loads(self.ws.recv(timeout=max(0.1, deadline - time.monotonic())))
            if msg.get("id") == self._id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg["result"]

    def screenshot(self) -> np.ndarray:
        import imageio.v2 as imageio

        png = base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])
        return imageio.imread(io.BytesIO(png))[..., :3]


@contextlib.contextmanager
def chromium_page(url: str, profile: pathlib.Path, timeout: float = 30.0):
    """Headless Chromium showing `url`; yields its Page; the browser is ended on exit."""
    from websockets.sync.client import connect

    proc = subprocess.Popen([CHROMIUM, *BROWSER_FLAGS, f"--user-data-dir={profile}", url],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        port_file, deadline = profile / "DevToolsActivePort", time.monotonic() + timeout
        while not (port_file.is_file() and port_file.read_text().strip()):
            if proc.poll() is not None or time.monotonic() > deadline:
                pytest.fail(f"chromium did not start its DevTools endpoint (exit status {proc.poll()})")
            time.sleep(0.1)
        port = port_file.read_text().split()[0]
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as r:
            ws_url = next(t["webSocketDebuggerUrl"] for t in json.load(r) if t["type"] == "page")
        with connect(ws_url, max_size=None, open_timeout=10) as ws:
            yield Page(ws)
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def colour_counts(img: np.ndarray) -> tuple[int, int, int]:
    """(robot-orange, ghost-blue) pixels in the scene area (left of the GUI panel, below the GPU notice), and
    pixels of the panel's blue Play button (the controls are there)."""
    h, w = img.shape[:2]
    x = img[int(0.25 * h): int(0.95 * h), int(0.05 * w): int(0.6 * w)].astype(int)
    r, g, b = x[..., 0], x[..., 1], x[..., 2]
    panel = img[:, int(0.6 * w):].astype(int)
    button = np.all(np.abs(panel - np.array([34, 139, 230])) < 30, axis=-1)  # Mantine's blue
    return int(((r - b > 90) & (r - g > 40)).sum()), int(((b - r > 40) & (b > 150)).sum()), int(button.sum())


def wait_for(page: Page, ok, timeout: float = 60.0) -> np.ndarray:
    """Screenshots until `ok(counts)` (the client fades the scene in, on a slow software GL)."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            img = page.screenshot()
        except RuntimeError:  # the tab is still being (re)attached while the page loads
            if time.monotonic() > deadline:
                raise
            img = None
        if img is not None and (ok(colour_counts(img)) or time.monotonic() > deadline):
            return img
        time.sleep(0.5)


@pytest.mark.skipif(CHROMIUM is None, reason="no chromium binary (apt-get install chromium; .ci/run does)")
def test_page_shows_robot_and_ghost(results, tmp_path):
    import imageio.v2 as imageio

    pytest.importorskip("viser", reason="viser not installed (make install installs the viz extra)")
    view = replay.serve(results, CLIP, host="127.0.0.1", port=0)
    try:
        view.slider.value = 40  # mid-squat; the robot (stopped at frame 333) and the ghost both move
        with chromium_page(view.url, tmp_path / "profile") as page:
            shown = wait_for(page, lambda c: c[0] > 1500 and c[1] > 500 and c[2] > 1000)
            imageio.imwrite(tmp_path / "replay.png", shown)
            if os.environ.get("REPLAY_SCREENSHOT"):
                imageio.imwrite(os.environ["REPLAY_SCREENSHOT"], shown)
            robot_px, ghost_px, button_px = colour_counts(shown)
            assert shown.std() > 10, "blank page"
            assert robot_px > 1500, f"robot not visible ({robot_px} orange pixels; see {tmp_path / 'replay.png'})"
            assert ghost_px > 500, f"reference ghost not visible ({ghost_px} blue pixels)"
            assert button_px > 1000, "no Play button in the control panel"
            view.show_robot.value = False  # the GUI checkbox's callback hides the robot's scene node
            hidden = wait_for(page, lambda c: c[0] < robot_px // 20, timeout=30.0)
            assert colour_counts(hidden)[0] < robot_px // 20, "the orange pixels are not the robot's"
            assert np.any(hidden != shown)
    finally:
        view.close()
