"""Animated GIF (and MP4 where imageio's ffmpeg plugin is installed) of an episode.

For slides and model cards: each animation frame shows the step's frame (or "no frame"), its map with the
agent, and a caption with the step, the true action and, where predictions exist, the predicted one. The
canvas is 464 x 272 pixels (both multiples of 16, as H.264 wants).
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

from PIL import Image, ImageDraw

from liam_hf.viewer.episode import ViewEpisode
from liam_hf.viewer.images import fit_frame, map_window, no_frame_image, render_map

PANEL = 240  # the map's side in pixels
WIDTH, HEIGHT = 2 * PANEL - 16, PANEL + 32
FRAME_SIZE = PANEL - 16


def _caption(ep: ViewEpisode, t: int) -> tuple[str, tuple[int, int, int]]:
    who = "agent" if ep.source == "rollout" else "true"
    text = f"{t}/{ep.num_steps - 1}  {who}: {ep.actions[t]}"
    if ep.objects[t]:
        text += f" ({ep.objects[t]})"
    if t in ep.failures:
        return text + "  FAILED", (190, 20, 30)
    pred = ep.prediction
    if pred is None or t >= len(pred.actions):
        return text, (30, 30, 30)
    text += f"   predicted: {pred.actions[t]}"
    return text, ((20, 120, 50) if pred.actions[t] == ep.actions[t] else (190, 20, 30))


def animation_frames(ep: ViewEpisode) -> list[Image.Image]:
    """One RGB image per step (WIDTH x HEIGHT)."""
    out = []
    window = map_window(ep.maps, ep.poses)
    for t in range(ep.num_steps):
        canvas = Image.new("RGB", (WIDTH, HEIGHT), (255, 255, 255))
        frame = fit_frame(ep.frames[t], FRAME_SIZE) if ep.frames else no_frame_image(FRAME_SIZE)
        canvas.paste(frame, ((FRAME_SIZE - frame.width) // 2, (PANEL - frame.height) // 2))
        canvas.paste(render_map(ep.maps[t], ep.poses[t], window, size=PANEL), (FRAME_SIZE, 0))
        text, color = _caption(ep, t)
        ImageDraw.Draw(canvas).text((6, PANEL + 10), text, fill=color)
        out.append(canvas)
    return out


def mp4_available() -> bool:
    """Whether imageio and its ffmpeg plugin are installed (then MP4s are written beside the GIFs)."""
    return all(importlib.util.find_spec(m) is not None for m in ("imageio", "imageio_ffmpeg"))


def write_gif(frames: list[Image.Image], path: str | os.PathLike, fps: float = 4.0) -> Path:
    """Write images as a looping animated GIF."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    frames[0].save(
        tmp,
        format="GIF",
        save_all=True,
        append_images=frames[1:],
        duration=round(1000 / fps),
        loop=0,
        optimize=True,
    )
    os.replace(tmp, path)  # never a half-written file under the final name
    return path


def write_mp4(frames: list[Image.Image], path: str | os.PathLike, fps: float = 4.0) -> Path:
    """Write images as an H.264 MP4 (needs imageio and imageio-ffmpeg)."""
    import imageio.v2 as imageio
    import numpy as np

    path = Path(path)
    tmp = path.with_name(path.stem + ".tmp.mp4")
    with imageio.get_writer(tmp, fps=fps, codec="libx264", macro_block_size=16) as writer:
        for frame in frames:
            writer.append_data(np.asarray(frame))
    os.replace(tmp, path)
    return path


def write_animations(ep: ViewEpisode, directory: str | os.PathLike, fps: float = 4.0) -> list[Path]:
    """`<key>.gif` in `directory`, and `<key>.mp4` where `mp4_available()`."""
    frames = animation_frames(ep)
    directory = Path(directory)
    out = [write_gif(frames, directory / f"{ep.key}.gif", fps)]
    if mp4_available():
        out.append(write_mp4(frames, directory / f"{ep.key}.mp4", fps))
    return out
