"""The layered demo (diffffd demo --puppet): its files, and its scene replays."""

from __future__ import annotations

import numpy as np
from PIL import Image

from diffffd._cli import main
from diffffd._io.layers import read_layers
from diffffd._io.puppetfile import load_puppet


def test_demo_puppet_writes_a_layered_character_that_replays(tmp_path, capsys):
    out = tmp_path / "demo"
    args = ["demo", "--puppet", "-o", str(out), "--levels", "1", "--fps", "2", "--duration", "2"]
    assert main([*args, "--no-progress"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["character.ora", "puppet.gif", "puppet.json"]
    pic = read_layers(out / "character.ora")
    puppet = load_puppet(out / "puppet.json")
    assert [la.name for la in pic.layers] == list(puppet.names)
    assert puppet.parts[puppet.index("arm")].parent == "torso"
    assert puppet.parts[puppet.index("shine")].clip == "head"
    assert len(puppet.order_keys) == 1
    assert (
        main(["animate", str(out / "puppet.json"), "-o", str(tmp_path / "r.gif"), "--no-progress"])
        == 0
    )
    gif, replay = Image.open(out / "puppet.gif"), Image.open(tmp_path / "r.gif")
    assert gif.n_frames == replay.n_frames == 5
    for i in range(5):
        gif.seek(i)
        replay.seek(i)
        assert (np.asarray(gif.convert("RGB")) == np.asarray(replay.convert("RGB"))).all()
