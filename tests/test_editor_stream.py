"""The editor server's pose stream: the finest positions it recomputes row by row for the
rows a pose change reaches are bitwise the full product (``Document.positions``), through
drags, pins, tag handles, topology edits and undo."""

from __future__ import annotations

import numpy as np
from zoo import textured_disk

from diffffd._editor.document import Document
from diffffd._editor.server import PoseStream


def test_pose_stream_equals_the_full_product_bitwise(tmp_path):
    doc = Document(image=textured_disk(96), image_path=tmp_path / "disk.png", levels=3)
    doc.auto_mesh(n_points=60, pin_border=False)
    stream = PoseStream()
    rng = np.random.default_rng(0)
    partial = 0

    def check():
        nonlocal partial
        before = None if stream.finest is None else stream.finest.copy()
        finest, rows = stream(doc, doc.state)
        want = doc.positions()
        np.testing.assert_array_equal(finest, want)
        if rows is not None:
            partial += 1
            others = np.setdiff1d(np.arange(len(want)), rows)
            # the rows left out really did not change
            np.testing.assert_array_equal(before[others], want[others])

    check()
    mesh = doc.state.mesh
    tagged = set(mesh.interpolating)
    free = [v for v in range(mesh.n_points) if v not in tagged]
    for step in range(40):
        v = int(rng.choice(free))
        x, y = (float(c) for c in doc.state.points[v])
        doc.drag("start", v, x, y, mode="pose")
        check()
        for _ in range(3):
            x, y = x + rng.normal(0, 1.5), y + rng.normal(0, 1.5)
            doc.drag("move", v, x, y, mode="pose")
            check()
        doc.drag("end", v, x, y, mode="pose")
        check()
        if step == 10:
            doc.toggle_pin(free[0])  # pins: as-rigid-as-possible drags move many points
            doc.toggle_pin(free[-1])
            check()
        if step == 20:
            doc.toggle_tag(free[1])  # a new tag: a new surface
            check()
            j = list(doc.state.mesh.interpolating).index(free[1])
            doc.tag_drag("start", free[1], 1.0, 0.0)
            for t in (1.3, 1.7):
                doc.tag_drag("move", free[1], t, 0.2 * t)
                check()
            doc.tag_drag("end", free[1], 1.7, 0.34)
            check()
            assert doc.state.tension[j] == 1.7
        if step == 30:
            doc.undo()
            check()
    assert partial > 40  # most single-point moves took the row-by-row path
