"""Offscreen videos: robot + translucent reference ghost to mp4 (EGL/OSMesa), and the clear error when no
headless GL backend works."""

import imageio.v2 as imageio
import mujoco
import numpy as np
import pytest

from eval import video
from eval.observe import FRAME
from eval.sets import clip_refs
from heracles_jax import robot
from heracles_jax.motion import library, synthetic


@pytest.fixture(scope="module")
def clip():
    cl = synthetic.synthetic_clips()
    lib, meta = library.library_from_clips([cl[2]], fk="host")
    return clip_refs(lib, meta)[0]


@pytest.fixture(scope="module")
def renderer():
    try:
        r = video.OffscreenRenderer(robot.load_mj_model(), 96, 72)
    except video.RenderingUnavailable as e:
        pytest.skip(f"no headless GL here: {e}")
    yield r
    r.close()


def test_ghost_is_drawn_translucent(renderer, clip):
    m = renderer.model
    d, g = mujoco.MjData(m), mujoco.MjData(m)
    q = FRAME.unpack(clip.frames[0])["qpos"]
    d.qpos[:] = q
    g.qpos[:] = q
    g.qpos[1] += 0.6  # the ghost beside the robot
    mujoco.mj_kinematics(m, d)
    mujoco.mj_kinematics(m, g)
    alone = renderer.render(d)
    both = renderer.render(d, g)
    assert alone.shape == (72, 96, 3) and alone.std() > 5  # a real picture
    changed = np.any(alone != both, axis=-1)
    assert changed.mean() > 0.01  # the ghost adds pixels
    opaque = renderer.render(d, g, ghost_rgba=(0.25, 0.6, 1.0, 1.0))
    assert np.any(opaque[changed] != both[changed])  # alpha matters: the default ghost is see-through


@pytest.mark.filterwarnings("ignore:os.fork")
def test_render_rollout_mp4(renderer, clip, tmp_path):
    q = FRAME.unpack(clip.frames[:6])["qpos"].astype(np.float64)
    path = video.render_rollout(renderer.model, q, clip, tmp_path / "v" / "a.mp4", width=96, height=72)
    frames = [f for f in imageio.get_reader(str(path))]
    assert len(frames) == 6 and frames[0].shape == (72, 96, 3)


def test_no_backend_gives_a_clear_error(monkeypatch):
    def fail(backend, w, h):
        raise OSError(f"cannot load lib{backend}")

    monkeypatch.setattr(video, "_context", fail)
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    with pytest.raises(video.RenderingUnavailable, match="MUJOCO_GL=egl or MUJOCO_GL=osmesa") as e:
        video.open_context(8, 8)
    assert "egl: OSError: cannot load libegl" in str(e.value) and "osmesa: OSError" in str(e.value)


@pytest.mark.filterwarnings("ignore:os.fork")
def test_video_of_an_evaluation_job(renderer, clip, tmp_path):
    from eval import parallel, policy
    from eval.rollout import RolloutConfig
    from eval.sets import ClipRef

    trk = policy.export_untrained_tracker(tmp_path / "trk")
    short = ClipRef(clip.name, clip.category, clip.frames[:12], clip.win[:12], clip.fps)
    job = parallel.Job(0, policy.MethodSpec("iFSQ", str(trk)), "full", short, RolloutConfig(), seed=0,
                       video=str(tmp_path / "job.mp4"))
    res = parallel.Session().run(job)
    assert res["video"] == str(tmp_path / "job.mp4") and "qpos" not in res
    assert len([f for f in imageio.get_reader(res["video"])]) == res["simulated"] == 12
