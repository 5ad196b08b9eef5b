"""Replay recorded rollouts in a browser: `python -m eval.replay RESULTS --clip NAME`.

    python -m eval.sim2sim --record 3 --out runs/eval     # record the first 3 clips of each set
    python -m eval.replay runs/eval --list                 # what was recorded
    python -m eval.replay runs/eval --clip squat@0 [--method iFSQ] [--set full] [--port 8080] [--host 127.0.0.1]

The robot (orange) and the reference (a translucent blue ghost of the same robot) are drawn from our MJCF
(`models/g1/`): every robot geom is a primitive mesh placed by CPU MuJoCo forward kinematics
(`mj_kinematics`) of each frame's qpos, precomputed for the whole clip. The panel has the frame slider,
play/pause, the playback speed, show robot / reference, follow-camera and, when the clip was recorded for
several methods or sets, a choice between them. The viewer is viser, which serves its own web client from
the Python package (no CDN: it works offline); install it with `make install` (the `viz` extra).
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import sys
import threading
import time
from collections.abc import Sequence
from typing import Any

import mujoco
import numpy as np

from eval import trajectories
from heracles_jax import cli, robot

ROBOT_RGB = (235, 120, 40)
GHOST_RGB = (64, 153, 255)
GHOST_OPACITY = 0.3  # as the videos' ghost (eval.video.GHOST_RGBA)
TICK_S = 1.0 / 30.0  # playback loop period
SPHERE, CAPSULE, BOX = (int(mujoco.mjtGeom.mjGEOM_SPHERE), int(mujoco.mjtGeom.mjGEOM_CAPSULE),
                        int(mujoco.mjtGeom.mjGEOM_BOX))


# ---------------------------------------------------------------------------------------------------------
# geometry


def robot_geoms(model: mujoco.MjModel) -> np.ndarray:
    """Ids of the robot's geoms (every geom not on the world body); ValueError for a type we cannot draw."""
    ids = np.flatnonzero(model.geom_bodyid != 0)
    for g in ids:
        if int(model.geom_type[g]) not in (SPHERE, CAPSULE, BOX):
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, int(g)) or f"#{g}"
            raise ValueError(f"geom {name}: type {mujoco.mjtGeom(model.geom_type[g]).name} is not drawn")
    return ids


def capsule_mesh(radius: float, half_length: float, segments: int = 16,
                 rings: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """(vertices, faces) of a capsule along z (a sphere when half_length is 0), outward-facing triangles."""
    phi = np.concatenate([np.linspace(np.pi / 2, 0, rings + 1), np.linspace(0, -np.pi / 2, rings + 1)])
    off = np.repeat([half_length, -half_length], rings + 1)
    th = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    v = np.stack([radius * np.cos(phi)[:, None] * np.cos(th)[None], radius * np.cos(phi)[:, None] * np.sin(th),
                  (radius * np.sin(phi) + off)[:, None] * np.ones_like(th)], axis=-1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(len(phi) - 1), np.arange(segments), indexing="ij")
    a, b = i * segments + j, i * segments + (j + 1) % segments
    c, d = a + segments, b + segments
    faces = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])
    return v.astype(np.float32), faces.astype(np.uint32)


def geom_poses(model: mujoco.MjModel, qpos: np.ndarray, geoms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World positions (T, G, 3) and wxyz orientations (T, G, 4) of `geoms` for each qpos row."""
    if qpos.ndim != 2 or qpos.shape[1] != model.nq:
        raise ValueError(f"qpos has shape {qpos.shape}, the G1 model needs (T, {model.nq})")
    d = mujoco.MjData(model)
    pos = np.empty((len(qpos), len(geoms), 3), np.float32)
    quat = np.empty((len(qpos), len(geoms), 4), np.float32)
    q = np.empty(4)
    for t, row in enumerate(qpos):
        d.qpos[:] = row
        mujoco.mj_kinematics(model, d)
        pos[t] = d.geom_xpos[geoms]
        for k, g in enumerate(geoms):
            mujoco.mju_mat2Quat(q, d.geom_xmat[g])
            quat[t, k] = q
    return pos, quat


@dataclasses.dataclass(frozen=True)
class Track:
    """One recording, ready to show: per-frame geom poses of the robot and of the reference."""

    entry: dict[str, Any]
    robot: tuple[np.ndarray, np.ndarray]
    ghost: tuple[np.ndarray, np.ndarray]
    root: np.ndarray  # (T, 3) robot root position (follow camera)
    fps: float

    @property
    def frames(self) -> int:
        return max(len(self.robot[0]), len(self.ghost[0]))

    @property
    def label(self) -> str:
        return f"{self.entry['method']} / {self.entry['set']}"


def load_track(folder: pathlib.Path, entry: dict[str, Any], model: mujoco.MjModel, geoms: np.ndarray) -> Track:
    path = folder / entry["file"]
    rec = trajectories.load(path)
    try:
        robot_p, ghost_p = geom_poses(model, rec["qpos"], geoms), geom_poses(model, rec["ref_qpos"], geoms)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
    return Track(entry, robot_p, ghost_p, rec["qpos"][:, :3].astype(np.float32), rec["fps"])


# ---------------------------------------------------------------------------------------------------------
# the viewer


def _import_viser():
    try:
        import viser
    except ImportError:
        raise cli.BadInputError("eval.replay needs viser: pip install -e '.[viz]' (make install installs it)") \
            from None
    return viser


def _add_robot(scene: Any, model: mujoco.MjModel, geoms: np.ndarray, root: str, rgb: tuple[int, int, int],
               opacity: float | None) -> tuple[Any, list[Any]]:
    """A frame node `root` with one mesh per geom under it; returns (frame, meshes)."""
    frame = scene.add_frame(root, show_axes=False)
    nodes = []
    for k, g in enumerate(geoms):
        size, name = model.geom_size[g], f"{root}/g{k}"
        if int(model.geom_type[g]) == BOX:
            nodes.append(scene.add_box(name, color=rgb, dimensions=tuple(2 * size), opacity=opacity))
            continue
        half = size[1] if int(model.geom_type[g]) == CAPSULE else 0.0
        v, f = capsule_mesh(float(size[0]), float(half))
        nodes.append(scene.add_mesh_simple(name, v, f, color=rgb, opacity=opacity, cast_shadow=opacity is None))
    return frame, nodes


class Replay:
    """A viser server showing one clip's recordings; `tick` advances playback, `show(t)` draws frame t."""

    def __init__(self, tracks: Sequence[Track], model: mujoco.MjModel, geoms: np.ndarray,
                 host: str = "127.0.0.1", port: int = 8080):
        viser = _import_viser()
        self.tracks, self.track = list(tracks), tracks[0]
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.clock, self.playing, self._shown = 0.0, False, 0
        self._lock = threading.Lock()
        scene = self.server.scene
        scene.set_up_direction("+z")
        # lights instead of the default environment map: its HDR processing costs seconds in software WebGL
        scene.configure_environment_map(None)
        scene.configure_default_lights(True, cast_shadow=True)
        scene.add_light_hemisphere("/sky", sky_color=(255, 255, 255), ground_color=(120, 110, 100), intensity=2.0)
        scene.add_grid("/floor", width=20.0, height=20.0, plane="xy", cell_size=0.5)
        self.ghost_frame, self.ghost = _add_robot(scene, model, geoms, "/reference", GHOST_RGB, GHOST_OPACITY)
        self.robot_frame, self.robot = _add_robot(scene, model, geoms, "/robot", ROBOT_RGB, None)
        self._build_gui()
        self.select(0)

    @property
    def url(self) -> str:
        host = self.server.get_host()
        return f"http://{'127.0.0.1' if host in ('0.0.0.0', '') else host}:{self.server.get_port()}"

    def _build_gui(self) -> None:
        gui = self.server.gui
        self.info = gui.add_markdown("")
        if len(self.tracks) > 1:
            labels = [t.label for t in self.tracks]
            self.choice = gui.add_dropdown("rollout", labels, initial_value=labels[0])
            self.choice.on_update(lambda _: self.select(labels.index(self.choice.value)))
        self.slider = gui.add_slider("frame", min=0, max=max(1, self.track.frames - 1), step=1, initial_value=0)
        self.slider.on_update(lambda _: self._on_slider())
        self.clock_text = gui.add_markdown("")
        self.play = gui.add_button("Play")
        self.play.on_click(lambda _: self.set_playing(not self.playing))
        self.speed = gui.add_slider("speed", min=0.1, max=2.0, step=0.05, initial_value=1.0)
        self.show_robot = gui.add_checkbox("robot", True)
        self.show_robot.on_update(lambda _: setattr(self.robot_frame, "visible", self.show_robot.value))
        self.show_ghost = gui.add_checkbox("reference", True)
        self.show_ghost.on_update(lambda _: setattr(self.ghost_frame, "visible", self.show_ghost.value))
        self.follow = gui.add_checkbox("follow camera", True)

    def select(self, i: int) -> None:
        """Show recording i (frame 0, camera on its start)."""
        self.track = tr = self.tracks[i]
        e = tr.entry
        fell = f"fell: stopped at {e.get('frames', 0) / tr.fps:.1f} s" if e.get("stopped") else "did not fall"
        self.info.content = (f"**{e['clip']}** · {e['method']} · {e['set']} · CR {100 * e.get('cr', np.nan):.1f} % · "
                             f"{fell}")
        x, y, z = tr.root[0]
        self.server.initial_camera.position = (x + 2.0, y - 2.0, 1.2)
        self.server.initial_camera.look_at = (x, y, 0.6)
        self.slider.max = max(1, tr.frames - 1)
        self.clock = 0.0
        if self.slider.value != 0:
            self.slider.value = 0
        else:
            self.show(0)

    def set_playing(self, playing: bool) -> None:
        self.playing = playing
        self.play.label = "Pause" if playing else "Play"

    def _on_slider(self) -> None:
        v = int(self.slider.value)
        if int(self.clock) != v:  # moved by the user (not by tick)
            self.clock = float(v)
        self.show(v)

    def show(self, t: int) -> None:
        """Draw frame t (the robot stays at its last frame after an early stop)."""
        tr = self.track
        with self._lock, self.server.atomic():
            for nodes, (pos, quat) in ((self.robot, tr.robot), (self.ghost, tr.ghost)):
                k = min(t, len(pos) - 1)
                for n, node in enumerate(nodes):
                    node.position = pos[k, n]
                    node.wxyz = quat[k, n]
            if self.follow.value:
                self._follow(tr.root[min(self._shown, len(tr.root) - 1)], tr.root[min(t, len(tr.root) - 1)])
            self._shown = t
            self.clock_text.content = f"t = {t / tr.fps:.2f} s of {tr.frames / tr.fps:.2f} s" + (
                " (robot stopped)" if t >= len(tr.robot[0]) else "")

    def _follow(self, before: np.ndarray, now: np.ndarray) -> None:
        shift = np.array([now[0] - before[0], now[1] - before[1], 0.0])
        if not np.any(shift):
            return
        for client in self.server.get_clients().values():
            cam = client.camera
            if cam.update_timestamp > 0:
                cam.position = cam.position + shift

    def tick(self, dt: float) -> None:
        """Advance playback by dt seconds of wall time (loops at the end)."""
        if not self.playing:
            return
        self.clock += dt * float(self.speed.value) * self.track.fps
        if self.clock >= self.track.frames:
            self.clock = 0.0
        self.slider.value = int(self.clock)

    def run_forever(self) -> None:
        last = time.monotonic()
        while True:
            time.sleep(TICK_S)
            now = time.monotonic()
            self.tick(now - last)
            last = now

    def close(self) -> None:
        self.server.stop()


def serve(results: str | pathlib.Path, clip: str, method: str | None = None, set_name: str | None = None,
          host: str = "127.0.0.1", port: int = 8080) -> Replay:
    """Load the recordings of `clip` from an evaluation folder and start the viewer (ValueError / OSError
    name the file and the problem)."""
    folder, entries = trajectories.read_index(results)
    chosen = trajectories.select(entries, clip, method, set_name, where=str(folder / trajectories.INDEX))
    model = robot.load_mj_model()
    geoms = robot_geoms(model)
    tracks = [load_track(folder, e, model, geoms) for e in chosen]
    return Replay(tracks, model, geoms, host, port)


# ---------------------------------------------------------------------------------------------------------
# main


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m eval.replay", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("results", help="an evaluation output folder (eval.sim2sim --out) recorded with --record")
    p.add_argument("--clip", help="clip name (see --list)")
    p.add_argument("--method", default=None, help="only this method's rollout (default: all, switchable)")
    p.add_argument("--set", dest="set_name", default=None, help="only this set's rollout")
    p.add_argument("--list", action="store_true", help="print the recorded clips and exit")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8080, help="first port to try (the next free one is taken)")
    p.add_argument("--paused", action="store_true", help="start paused on frame 0")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    with cli.bad_input((ValueError, OSError, KeyError)):
        if args.list:
            print(trajectories.listing(trajectories.read_index(args.results)[1]))
            return 0
        if not args.clip:
            cli.fail("--clip NAME is required (or --list to see the recorded clips)")
        replay = serve(args.results, args.clip, args.method, args.set_name, args.host, args.port)
    print(f"replay of {args.clip} ({', '.join(t.label for t in replay.tracks)}): open {replay.url} "
          "(Ctrl-C to stop)", flush=True)
    replay.set_playing(not args.paused)
    try:
        replay.run_forever()
    except KeyboardInterrupt:
        pass
    finally:
        replay.close()
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main))
