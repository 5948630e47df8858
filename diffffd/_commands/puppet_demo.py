"""The layered demo (``diffffd demo --puppet``): a character of four layers made from
scikit-image's astronaut portrait, whose arm swings off the torso and shows what is painted
behind it.

The layers, bottom first: ``background`` (the portrait, dimmed), ``torso`` (an ellipse of the
suit, painted in full, also where the arm covers it), ``head`` (a disc of the face, bound to
the torso), ``arm`` (a capsule of the suit, tinted, over the torso, bound to it) and ``shine``
(a soft stripe clipped by the head, so it only shows on the face). The torso sways (the head
and the arm follow it), the arm swings down and out, the shine slides across the face, and an
order key puts the arm behind the torso for the last second. The demo writes
``character.ora`` (the layered picture), ``puppet.json`` (scene format 2.0, its parts'
pictures read from ``character.ora``) and ``puppet.gif``: ``diffffd animate
OUTDIR/puppet.json -o replay.gif`` replays it.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np

from diffffd._keyframes import Pose
from diffffd._puppet import Layer, LayeredImage, OrderKey, Puppet, puppet_from_layers
from diffffd._scene import Playback

__all__ = ["PUPPET_DEMO_FILES", "character_layers", "character_puppet", "write_puppet_demo"]

#: The files ``diffffd demo --puppet`` writes.
PUPPET_DEMO_FILES = ("character.ora", "puppet.json", "puppet.gif")
_S = 256  # canvas side
SHOULDER = np.array([150.0, 132.0])
HIPS = np.array([128.0, 236.0])


def _resized(image: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    from skimage.transform import resize

    return resize(image, shape, order=1, anti_aliasing=True)


def _soft(mask_distance: np.ndarray) -> np.ndarray:
    """Alpha from a signed distance in pixels (negative inside): one pixel of soft edge."""
    return np.clip(0.5 - mask_distance, 0.0, 1.0)


def character_layers() -> LayeredImage:
    """The demo character's layers on a 256 x 256 canvas (see the module docstring)."""
    from diffffd._demo import astronaut_image

    photo = astronaut_image()
    yy, xx = np.mgrid[:_S, :_S].astype(np.float64)
    back = _resized(photo, (_S, _S)) * 0.35 + 0.1
    suit = _resized(photo[300:512, 60:380], (_S, _S))
    # torso: an ellipse, all of it painted (also under the arm)
    d = (np.hypot((xx - 128) / 52, (yy - 175) / 72) - 1) * 52
    torso = np.dstack([suit, _soft(d)])
    # head: a disc of the face
    face = _resized(photo[30:190, 150:310], (_S, _S))
    d = np.hypot(xx - 128, yy - 68) - 44
    head = np.dstack([np.roll(face, (-60, 0), (0, 1)), _soft(d)])
    # arm: a capsule from the shoulder to the right, tinted orange
    t = np.clip((xx - 150) / 70, 0, 1)
    d = np.hypot(xx - (150 + 70 * t), yy - 132) - 13
    arm_colour = np.roll(suit, (40, -30), (0, 1)) * [1.0, 0.6, 0.3] + [0.25, 0.1, 0.0]
    arm = np.dstack([np.clip(arm_colour, 0, 1), _soft(d)])
    # shine: a soft vertical stripe over the face
    d = np.abs(xx - 100) - 6
    shine = np.dstack([np.ones((_S, _S, 3)), 0.6 * _soft(d) * (np.abs(yy - 68) < 50)])

    def crop(image: np.ndarray, name: str) -> Layer:
        """The image cut to its alpha's bounding box (with a margin), at that offset."""
        rows, cols = np.flatnonzero(image[..., 3].any(1)), np.flatnonzero(image[..., 3].any(0))
        y0, y1 = max(rows[0] - 2, 0), min(rows[-1] + 3, _S)
        x0, x1 = max(cols[0] - 2, 0), min(cols[-1] + 3, _S)
        return Layer(name, image[y0:y1, x0:x1].astype(np.float32), offset=(int(x0), int(y0)))

    return LayeredImage(
        (_S, _S),
        [
            Layer("background", back.astype(np.float32)),
            crop(torso, "torso"),
            crop(head, "head"),
            crop(arm, "arm"),
            crop(shine, "shine"),
        ],
    )


def _turned(points: np.ndarray, angle: float, pivot: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return (points - pivot) @ np.array([[c, s], [-s, c]]) + pivot


def character_puppet(
    picture: LayeredImage, *, levels: int = 3, fps: float = 12.0, duration: float = 4.0
) -> Puppet:
    """The demo puppet of ``picture`` (:func:`character_layers`, or the same read back from
    its file), keyed over ``duration`` seconds."""
    puppet = puppet_from_layers(
        picture,
        n_points=80,
        levels=levels,
        parents={"head": "torso", "arm": "torso", "shine": "head"},
        clips={"shine": "head"},
    )
    d = float(duration)
    times = [0.0, d * 0.3, d * 0.6, d]
    torso = puppet.parts[puppet.index("torso")].mesh.points
    sway = [0.0, 0.06, -0.05, 0.0]
    arm = puppet.parts[puppet.index("arm")].mesh.points
    swing = [0.0, 1.1, 0.4, 1.2]  # radians, clockwise on screen: the arm swings down
    shine = puppet.parts[puppet.index("shine")].mesh.points
    slide = [0.0, 28.0, 56.0, 0.0]
    keys = {
        "torso": [Pose(_turned(torso, a, HIPS), time=t) for a, t in zip(sway, times, strict=True)],
        "arm": [Pose(_turned(arm, a, SHOULDER), time=t) for a, t in zip(swing, times, strict=True)],
        "shine": [Pose(shine + [x, 0.0], time=t) for x, t in zip(slide, times, strict=True)],
    }
    for name, poses in keys.items():
        puppet = puppet.replace_part(name, poses=poses)
    behind = ["background", "arm", "torso", "head", "shine"]
    return dataclasses.replace(
        puppet,
        order_keys=[OrderKey(d * 0.75, behind)],
        playback=Playback(fps=fps, duration=d, background=0.0),
        metadata={"title": "diffffd layered demo"},
    )


def write_puppet_demo(
    outdir: str | os.PathLike = "diffffd-demo",
    *,
    levels: int = 3,
    fps: float = 12.0,
    duration: float = 4.0,
    progress: bool = True,
) -> list[Path]:
    """Write ``character.ora``, ``puppet.json`` and ``puppet.gif`` into ``outdir`` (created if
    missing; see the module docstring). Returns the paths written.

    Examples:
        >>> sorted(PUPPET_DEMO_FILES)
        ['character.ora', 'puppet.gif', 'puppet.json']
    """
    from diffffd._atomic import check_output
    from diffffd._commands.puppet import write_puppet_animation
    from diffffd._io.layers import read_layers, write_ora
    from diffffd._io.puppetfile import save_puppet

    out = check_output(outdir, folder=True, what="the demo's files")
    out.mkdir(exist_ok=True)
    ora = write_ora(out / "character.ora", character_layers())
    puppet = character_puppet(read_layers(ora), levels=levels, fps=fps, duration=duration)
    scene = save_puppet(out / "puppet.json", puppet)
    film = write_puppet_animation(out / "puppet.gif", puppet, progress=progress)
    return [ora, scene, film.path]
