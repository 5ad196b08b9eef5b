"""Sim-to-sim evaluation in CPU MuJoCo and the closed-loop Heracles runner (`python -m eval.sim2sim`).

Modules:
  observe   flat host<->jit layouts; the tracker observation of a MuJoCo state (same functions as the env)
  policy    tracker / generator artifacts, method specs (NAME=TRACKER[+GENERATOR][@k=v,...])
  rollout   `Runner`: one clip in CPU MuJoCo (200 Hz physics, 50 Hz jitted policy), metrics, early stop
  heracles  the generator's 25 Hz replanning into the tracker's reference buffer
  sets      full / discretized / fall-and-recovery sets from any motion library; the push protocol
  parallel  jobs and spawned worker processes (deterministic for a seed)
  report    markdown (Tab. 4/5/6 shape), JSON, CSV, robustness plot
  video     offscreen mp4 with a translucent reference ghost (EGL / OSMesa)
  sim2sim   the CLI
"""
