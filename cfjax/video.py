"""Episode videos of evaluation rollouts, rendered with MuJoCo's own ``mujoco.Renderer``.

Rendering needs an OpenGL context, which MuJoCo picks from ``MUJOCO_GL`` when ``mujoco`` is
first imported, long before a run knows it wants a video. So the frames are drawn in a child
process (``python -m cfjax.video JOB.npz``) with the backend chosen for it:

* :func:`gl_backend` finds one: ``MUJOCO_GL`` if set, else EGL (a GPU's, or Mesa's software
  EGL on a CPU), else OSMesa, each tried by rendering one tiny frame in a child process. None
  working raises :class:`VideoBackendError` naming what to install. A run calls it at start.
* :func:`write_env_videos` draws the first episodes of an evaluation's trajectories (made
  with ``record_qpos=True``); :func:`write_videos` saves the compiled model (MJB) and the
  episodes' ``qpos``, validity, instruction tokens and query steps into a job file and runs
  the child on it.
* The child renders each valid step from a fixed camera, prints the executor, the time, the
  current instruction and a "seam" marker on every step where a new chunk takes over, and
  writes one file per episode with imageio: MP4 when ``imageio-ffmpeg`` is installed, else GIF.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import os
import pathlib
import subprocess
import sys
import tempfile
from typing import Mapping, Sequence

import numpy as np

from cfjax import _platform

FORMATS = ("auto", "mp4", "gif")
BACKENDS = ("egl", "osmesa")
_PROBE = (
  "import mujoco\n"
  'm = mujoco.MjModel.from_xml_string(\'<mujoco><worldbody><geom size=".1"/></worldbody>'
  "</mujoco>')\n"
  "r = mujoco.Renderer(m, 8, 8)\n"
  "d = mujoco.MjData(m)\n"
  "mujoco.mj_forward(m, d)\n"
  "r.update_scene(d)\n"
  "r.render()\n"
  "r.close()\n"
)


class VideoBackendError(RuntimeError):
  """No OpenGL backend renders here (the message says what was tried and what to install)."""


def _probe(backend: str, timeout: float = 120.0) -> str:
  """'' when ``MUJOCO_GL=backend`` renders a frame in a child process, else the error."""
  env = {**os.environ, "MUJOCO_GL": backend}
  env.pop("PYOPENGL_PLATFORM", None)
  try:
    out = subprocess.run(
      [sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=timeout
    )
  except subprocess.TimeoutExpired:
    return f"timed out after {timeout:.0f} s"
  if out.returncode == 0:
    return ""
  lines = [ln for ln in (out.stderr or out.stdout).strip().splitlines() if ln.strip()]
  return lines[-1] if lines else f"exit code {out.returncode}"


def gl_backend() -> str:
  """The ``MUJOCO_GL`` value videos render with; raises :class:`VideoBackendError` if none
  works (``MUJOCO_GL`` when set, else EGL, then OSMesa)."""
  # A MUJOCO_GL that names no backend was set aside at import (cfjax._platform).
  requested = os.environ.get(_platform.REQUESTED_MUJOCO_GL)
  if requested is not None:
    raise VideoBackendError(
      f"--video: MUJOCO_GL={requested!r} names no OpenGL backend; set it to egl, osmesa or "
      "glx (or unset it to let cfjax pick one)"
    )
  chosen = os.environ.get("MUJOCO_GL", "").strip().lower()
  candidates = (chosen,) if chosen else BACKENDS
  tried = {}
  for backend in candidates:
    tried[backend] = _probe(backend)
    if not tried[backend]:
      return backend
  detail = "; ".join(f"MUJOCO_GL={b}: {e}" for b, e in tried.items())
  raise VideoBackendError(
    f"--video needs an OpenGL backend for mujoco.Renderer, and none works here ({detail}). "
    "Install EGL (a GPU driver's libEGL, or Mesa's: apt install libegl1 libegl-mesa0) or "
    "OSMesa (apt install libosmesa6), or set MUJOCO_GL to a backend that works; or run "
    "without --video."
  )


def video_format(fmt: str) -> str:
  """``"mp4"`` or ``"gif"`` for ``fmt`` in :data:`FORMATS` (auto: MP4 with imageio-ffmpeg)."""
  if fmt not in FORMATS:
    raise ValueError(f"video format must be one of {FORMATS}, got {fmt!r}")
  if fmt == "auto":
    return "mp4" if importlib.util.find_spec("imageio_ffmpeg") else "gif"
  if fmt == "mp4" and not importlib.util.find_spec("imageio_ffmpeg"):
    raise ValueError("video format mp4 needs imageio-ffmpeg (pip install imageio-ffmpeg)")
  return fmt


@dataclasses.dataclass(frozen=True)
class Episode:
  """One episode to render. ``qpos [T, nq]``, ``valid [T]``, ``instruction [T, W]`` int,
  ``seams [T]`` bool (a new chunk takes over at this step), ``label`` the executor."""

  qpos: np.ndarray
  valid: np.ndarray
  instruction: np.ndarray
  seams: np.ndarray
  label: str


def episodes_from_trajectory(traj, label: str, num: int) -> list[Episode]:
  """The first ``num`` episodes of a :class:`cfjax.rollouts.Trajectory` made with
  ``record_qpos=True``; seams are the query steps after the first (``k * query_period``)."""
  if traj.qpos is None:
    raise ValueError("episodes_from_trajectory needs a rollout made with record_qpos=True")
  qpos, valid, ins = (np.asarray(x) for x in (traj.qpos, traj.valid, traj.instruction))
  steps = qpos.shape[1]
  seams = (np.arange(steps) % traj.query_period == 0) & (np.arange(steps) > 0)
  if traj.query_period == 1:  # temporal ensembling: every step is a query, no seam to mark
    seams = np.zeros(steps, bool)
  return [
    Episode(qpos[b], valid[b] > 0, ins[b], seams, label) for b in range(min(num, qpos.shape[0]))
  ]


def write_videos(
  mj_model,
  episodes: Sequence[Episode],
  out_dir,
  *,
  vocab: Sequence[str],
  control_hz: float,
  fmt: str = "auto",
  backend: str | None = None,
  size: tuple[int, int] = (480, 360),
  stem: str = "episode",
) -> list[pathlib.Path]:
  """Renders ``episodes`` to ``out_dir/<stem>-<label>-<i>.<mp4|gif>`` in a child process.

  Args:
    mj_model: the compiled ``mujoco.MjModel`` (an env's ``mj_model``).
    episodes: what to render (:func:`episodes_from_trajectory`).
    vocab: the env's words (token id -> word; id 0 is padding).
    control_hz: frames per second of the video (one frame per control step).
    fmt: one of :data:`FORMATS`.
    backend: ``MUJOCO_GL`` value; default :func:`gl_backend`.
    size: (width, height) in pixels.

  Returns:
    The written paths.
  """
  import mujoco  # pylint: disable=import-outside-toplevel

  ext = video_format(fmt)
  backend = backend or gl_backend()
  out_dir = pathlib.Path(out_dir)
  out_dir.mkdir(parents=True, exist_ok=True)
  counts: dict[str, int] = {}
  names = []
  for ep in episodes:
    i = counts.get(ep.label, 0)
    counts[ep.label] = i + 1
    safe = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in ep.label)
    names.append(str(out_dir / f"{stem}-{safe}-{i}.{ext}"))
  with tempfile.TemporaryDirectory() as tmp:
    model_path = os.path.join(tmp, "model.mjb")
    mujoco.mj_saveModel(mj_model, model_path, None)
    job = os.path.join(tmp, "job.npz")
    arrays = {}
    for j, ep in enumerate(episodes):
      arrays.update(
        {
          f"qpos{j}": ep.qpos,
          f"valid{j}": ep.valid,
          f"instruction{j}": ep.instruction,
          f"seams{j}": ep.seams,
        }
      )
    meta = dict(
      model=model_path,
      outputs=names,
      labels=[ep.label for ep in episodes],
      vocab=list(vocab),
      fps=float(control_hz),
      size=list(size),
    )
    np.savez(job, meta=json.dumps(meta), **arrays)
    env = {**os.environ, "MUJOCO_GL": backend}
    env.pop("PYOPENGL_PLATFORM", None)
    out = subprocess.run(
      [sys.executable, "-m", "cfjax.video", job], env=env, capture_output=True, text=True
    )
    if out.returncode != 0:
      raise RuntimeError(
        f"rendering the videos failed (MUJOCO_GL={backend}):\n{out.stderr[-3000:]}"
      )
  return [pathlib.Path(n) for n in names]


def write_env_videos(
  env, trajectories: Mapping[str, object], out_dir, *, num: int, fmt: str = "auto", backend=None
) -> list[pathlib.Path]:
  """:func:`write_videos` of the first ``num`` episodes of each executor's trajectory
  (``{name: Trajectory}`` made with ``record_qpos=True``, e.g. an evaluation's) of ``env``."""
  episodes = [
    ep for name, traj in trajectories.items() for ep in episodes_from_trajectory(traj, name, num)
  ]
  return write_videos(
    env.mj_model,
    episodes,
    out_dir,
    vocab=env.vocab,
    control_hz=env.control_hz,
    fmt=fmt,
    backend=backend,
  )


# ----------------------------------------------------------------------------- the child


def _camera(mujoco):
  cam = mujoco.MjvCamera()
  cam.type = mujoco.mjtCamera.mjCAMERA_FREE
  cam.lookat[:] = (0.38, 0.0, 0.08)
  cam.distance = 1.05
  cam.azimuth = 200.0
  cam.elevation = -32.0
  return cam


def _annotate(frame: np.ndarray, lines: Sequence[str], seam: bool) -> np.ndarray:
  from PIL import Image, ImageDraw  # pylint: disable=import-outside-toplevel

  image = Image.fromarray(frame)
  draw = ImageDraw.Draw(image)
  draw.rectangle([0, 0, image.width, 14 * len(lines) + 6], fill=(0, 0, 0))
  for i, text in enumerate(lines):
    draw.text((6, 3 + 14 * i), text, fill=(255, 255, 255))
  if seam:
    h = image.height
    draw.rectangle([0, h - 22, 70, h], fill=(220, 40, 40))
    draw.text((8, h - 18), "seam", fill=(255, 255, 255))
  return np.asarray(image)


def _render_job(job: str) -> None:
  import imageio.v3 as iio  # pylint: disable=import-outside-toplevel
  import mujoco  # pylint: disable=import-outside-toplevel

  data = np.load(job)
  meta = json.loads(str(data["meta"]))
  model = mujoco.MjModel.from_binary_path(meta["model"])
  width, height = meta["size"]
  model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
  model.vis.global_.offheight = max(model.vis.global_.offheight, height)
  renderer = mujoco.Renderer(model, height, width)
  d = mujoco.MjData(model)
  cam = _camera(mujoco)
  vocab, fps = meta["vocab"], meta["fps"]
  try:
    for j, (path, label) in enumerate(zip(meta["outputs"], meta["labels"])):
      qpos, valid = data[f"qpos{j}"], data[f"valid{j}"]
      ins, seams = data[f"instruction{j}"], data[f"seams{j}"]
      frames = []
      for t in np.flatnonzero(valid):
        d.qpos[:] = qpos[t]
        mujoco.mj_forward(model, d)
        renderer.update_scene(d, camera=cam)
        words = " ".join(vocab[int(i)] for i in ins[t] if int(i) != 0)
        lines = [f"{label}   t = {t / fps:4.1f} s", f'"{words}"']
        frames.append(_annotate(renderer.render(), lines, bool(seams[t])))
      stacked = np.stack(frames)
      if path.endswith(".gif"):
        iio.imwrite(path, stacked, duration=1000.0 / fps, loop=0)
      else:
        iio.imwrite(path, stacked, fps=fps, codec="libx264")
  finally:
    renderer.close()


def main(argv: Sequence[str] | None = None) -> int:
  args = list(sys.argv[1:] if argv is None else argv)
  if len(args) != 1:
    print("usage: python -m cfjax.video JOB.npz (written by cfjax.video.write_videos)")
    return 2
  _render_job(args[0])
  return 0


if __name__ == "__main__":
  sys.exit(main())
