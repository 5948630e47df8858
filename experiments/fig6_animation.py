"""Figure 6 of the paper: frames of an animation made from a few keyed poses.

    python experiments/fig6_animation.py [--levels 3] [--frames 8]

The demo's face rig (``diffffd._demo``): interpolating points around the eyes and at the nose,
a slit between upper lip and nose, keyed poses with tension and normal changes. Writes
``fig6_frames.png`` (a contact sheet with the control mesh drawn on one frame) and
``config.json`` / ``metrics.json`` (interpolation error at the tagged vertices in every key, and
how far the nose's finest vertices move when only the lip moves) to
``experiments/results/fig6_animation/``.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _common import results_dir, write_json  # noqa: E402

from diffffd import Surface, render_frames  # noqa: E402
from diffffd._animate import RenderSettings  # noqa: E402
from diffffd._demo import astronaut_face_rig, astronaut_image, contact_sheet_figure  # noqa: E402
from diffffd._io.figures import save_figure  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--levels", type=int, default=3)
    parser.add_argument("--frames", type=int, default=8)
    args = parser.parse_args(argv)
    out = results_dir("fig6_animation")
    rig = astronaut_face_rig()
    surface = Surface(rig.mesh, levels=args.levels)
    image = astronaut_image()
    times = np.linspace(0.0, rig.keyframes.duration, args.frames, endpoint=False)
    poses = rig.keyframes.sample(times)
    look = RenderSettings(background="source")
    frames = [f for _, f in render_frames(surface, image, poses, render=look, progress=False)]
    save_figure(
        contact_sheet_figure(frames, times, surface, poses, mesh_on=2), out / "fig6_frames.png"
    )

    tags = list(rig.mesh.interpolating)
    errors = []
    for t in rig.keyframes.times:
        p = rig.keyframes(t)
        y = np.asarray(surface.evaluate(p.points, tension=p.tension, normal=p.normal))
        errors.append(float(np.abs(y[tags] - p.points[tags]).max()))
    lip = [v for k, v in rig.index.items() if k.startswith("lip:")]
    moved = rig.mesh.points.copy()
    moved[lip] += [0.0, 6.0]
    base = np.asarray(surface.evaluate(rig.mesh.points))
    delta = np.abs(np.asarray(surface.evaluate(moved)) - base).max(axis=1)
    nose = rig.index["nose_tip"]
    nose_faces = np.flatnonzero((rig.mesh.triangles == nose).any(axis=1))
    nose_fine = np.unique(surface.triangles[np.isin(surface.face_parent, nose_faces)])
    metrics = {
        "max_interpolation_error_px_per_key": errors,
        "nose_max_motion_px_when_lip_moves_6px": float(delta[nose_fine].max()),
        "finest_triangles": int(surface.triangles.shape[0]),
    }
    write_json(out / "config.json", vars(args))
    write_json(out / "metrics.json", metrics)
    print(metrics)
    print(f"wrote {out / 'fig6_frames.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
