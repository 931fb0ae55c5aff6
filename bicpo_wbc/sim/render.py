"""Offscreen RGB frames of a scene's named cameras, with mujoco.Renderer.

On a machine without a display, render on the CPU with EGL (Mesa): set the environment variable
MUJOCO_GL=egl before mujoco is first imported (MuJoCo picks its OpenGL backend at import time),
e.g. `MUJOCO_GL=egl python ...`. Small frames render fast enough there for videos and small
image datasets (shadows off, `bicpo_wbc.sim.scenes`).

`caption_frame` puts text bands above and below a frame (what a person watching a video needs:
the method, the instruction, the time, the last handoff) and, on the frame of a handoff, a border
of HANDOFF_COLOR around the picture; `write_gif` saves such frames as an animated GIF.
"""

from __future__ import annotations

import textwrap
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
from PIL import Image, ImageDraw, ImageFont

from bicpo_wbc.sim.errors import RenderError
from bicpo_wbc.sim.scenes import Scene


class SceneRenderer:
    """Renders a scene's cameras at a fixed resolution.

    Args:
        scene: the scene; frames show its current state (as of the last forward or step).
        cameras: camera names, in frame order; default: all of the scene's cameras.
        width, height: frame size, pixels.

    Raises:
        RenderError: an unknown camera, or no OpenGL context.
    """

    def __init__(self, scene: Scene, cameras: Sequence[str] | None = None, width: int = 64, height: int = 64):
        self.scene = scene
        self.cameras = tuple(scene.cameras if cameras is None else cameras)
        unknown = [c for c in self.cameras if c not in scene.cameras]
        if unknown:
            raise RenderError(f"unknown cameras {unknown}; the {scene.suite} scene has {list(scene.cameras)}")
        try:
            self._renderer = mujoco.Renderer(scene.model, height=height, width=width)
        except Exception as exc:  # MuJoCo raises FatalError or backend-specific errors here
            raise RenderError(
                f"no OpenGL context for offscreen rendering ({exc}); on a machine without a display set "
                "MUJOCO_GL=egl before importing mujoco"
            ) from exc

    def render(self, camera: str) -> np.ndarray:
        """One RGB frame (height, width, 3), uint8, of the named camera."""
        if camera not in self.cameras:
            raise RenderError(f"camera {camera!r} is not one of this renderer's {list(self.cameras)}")
        self._renderer.update_scene(self.scene.data, camera=camera)
        return self._renderer.render()

    def render_all(self) -> np.ndarray:
        """Frames of all the renderer's cameras, (c, height, width, 3), uint8."""
        return np.stack([self.render(camera) for camera in self.cameras])

    def close(self) -> None:
        """Free the OpenGL context."""
        self._renderer.close()

    def __enter__(self) -> "SceneRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


#: RGB of the handoff marker: the border around the picture and the footer text of a handoff frame
#: (far from the scenes' colors: table, blocks, targets, arm).
HANDOFF_COLOR = (255, 200, 0)
#: Width of the handoff border, pixels.
BORDER = 8
_BAND = (24, 24, 24)
_TEXT = (235, 235, 235)
_DIM = (170, 170, 170)
_MARGIN = 6  # text inset, pixels


@dataclass(frozen=True)
class Caption:
    """The text of one frame.

    Attributes:
        header: lines above the picture (method, instruction); long lines are wrapped.
        footer: lines below it (time, the last handoff).
        handoff: this frame shows a handoff: a HANDOFF_COLOR border around the picture and the
            footer in HANDOFF_COLOR.
    """

    header: tuple[str, ...]
    footer: tuple[str, ...]
    handoff: bool = False


def caption_font(size: int = 15) -> ImageFont.FreeTypeFont:
    """DejaVu Sans at `size` pixels, the font that ships with matplotlib."""
    import matplotlib

    path = Path(matplotlib.get_data_path()) / "fonts" / "ttf" / "DejaVuSans.ttf"
    try:
        return ImageFont.truetype(str(path), size)
    except OSError as exc:
        raise RenderError(f"cannot load the caption font {path}: {exc}") from exc


def wrap_text(lines: Sequence[str], font: ImageFont.FreeTypeFont, width: int) -> list[str]:
    """`lines` wrapped at word boundaries to fit, in `font`, a frame `width` pixels wide inside
    its text margins (a word longer than that stays on a line of its own)."""
    room = width - 2 * _MARGIN
    out = []
    for line in lines:
        words = max(8, int(room / font.getlength("n")))
        while words > 8 and any(font.getlength(part) > room for part in textwrap.wrap(line, words)):
            words -= 2
        out += textwrap.wrap(line, words) or [""]
    return out


def caption_frame(
    image: np.ndarray,
    caption: Caption,
    *,
    header_lines: int,
    footer_lines: int,
    font: ImageFont.FreeTypeFont,
) -> Image.Image:
    """The picture `image` (h, w, 3) uint8 between a header band of `header_lines` text lines
    and a footer band of `footer_lines` (fixed, so that the frames of a video share one size;
    lines beyond them after wrapping, `wrap_text`, are dropped), with the handoff border when
    `caption.handoff`. The footer's first line is drawn in white, the others in gray, or in
    HANDOFF_COLOR on a handoff frame.

    Returns:
        an RGB image (w, h + both bands): the picture starts at y = the header band's height.
    """
    height, width = image.shape[:2]
    line = int(font.size * 1.3)
    top, bottom = header_lines * line + 8, footer_lines * line + 8
    canvas = Image.new("RGB", (width, height + top + bottom), _BAND)
    canvas.paste(Image.fromarray(np.ascontiguousarray(image[..., :3])), (0, top))
    draw = ImageDraw.Draw(canvas)
    header = wrap_text(caption.header, font, width)[:header_lines]
    footer = [(text, i) for i, entry in enumerate(caption.footer) for text in wrap_text([entry], font, width)]
    for row, text in enumerate(header):
        draw.text((_MARGIN, 4 + row * line), text, font=font, fill=_TEXT)
    color = HANDOFF_COLOR if caption.handoff else _DIM
    for row, (text, i) in enumerate(footer[:footer_lines]):
        draw.text((_MARGIN, top + height + 4 + row * line), text, font=font, fill=_TEXT if i == 0 else color)
    if caption.handoff:
        draw.rectangle((0, top, width - 1, top + height - 1), outline=HANDOFF_COLOR, width=BORDER)
    return canvas


def write_gif(frames: Sequence[Image.Image], path: Path, durations_ms: Sequence[int]) -> Path:
    """An animated GIF of `frames` (one size, RGB), frame i shown `durations_ms[i]` ms, looping.
    Each frame gets its own 256-color palette without dithering, so flat colors (text, the
    handoff border) stay flat.

    Raises:
        RenderError: no frames, frames of different sizes, or a durations list of another length.
    """
    if not frames:
        raise RenderError("a GIF needs at least one frame")
    if len({frame.size for frame in frames}) != 1:
        raise RenderError(f"frames of one GIF must share a size, got {sorted({f.size for f in frames})}")
    if len(durations_ms) != len(frames):
        raise RenderError(f"{len(durations_ms)} durations for {len(frames)} frames")
    palette = [f.quantize(256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE) for f in frames]
    path.parent.mkdir(parents=True, exist_ok=True)
    palette[0].save(path, save_all=True, append_images=palette[1:], duration=list(durations_ms), loop=0)
    return path

