"""Layered pictures: OpenRaster, PSD (psd-tools) and PNG folders (diffffd._io.layers)."""

from __future__ import annotations

import zipfile

import numpy as np
import pytest
from PIL import Image

from diffffd._errors import FileFormatError, LayerWarning
from diffffd._io.layers import read_layers, write_ora
from diffffd._puppet import Layer, LayeredImage


def _rgba(h, w, seed):
    rng = np.random.default_rng(seed)
    a = np.round(rng.random((h, w, 4)) * 255) / 255  # exact in 8 bits
    a[..., 3] = np.round(rng.uniform(0.2, 1.0, (h, w)) * 255) / 255
    return a.astype(np.float32)


@pytest.fixture
def picture():
    return LayeredImage(
        (20, 24),
        [
            Layer("back", _rgba(20, 24, 0)),
            Layer("torso", _rgba(10, 8, 1), offset=(6, 5), opacity=0.5, group=("body",)),
            Layer("arm", _rgba(4, 9, 2), offset=(10, 7), visible=False, group=("body", "left")),
            Layer("hat", _rgba(3, 5, 3), offset=(-2, -1)),
        ],
    )


def _same(a: LayeredImage, b: LayeredImage):
    assert a.shape == b.shape
    assert [la.name for la in a.layers] == [lb.name for lb in b.layers]
    for la, lb in zip(a.layers, b.layers, strict=True):
        assert (la.offset, la.visible, la.group, la.blend) == (
            lb.offset,
            lb.visible,
            lb.group,
            lb.blend,
        )
        assert la.opacity == pytest.approx(lb.opacity, abs=1 / 255)
        np.testing.assert_allclose(la.image, lb.image, atol=1e-6)


def test_ora_round_trip_keeps_hidden_layers_groups_offsets(tmp_path, picture):
    path = write_ora(tmp_path / "c.ora", picture)
    with zipfile.ZipFile(path) as zf:
        assert zf.infolist()[0].filename == "mimetype"
        assert zf.read("mimetype") == b"image/openraster"
    back = read_layers(path)
    _same(picture, back)
    # the flattened picture leaves the hidden arm out
    flat = back.flatten()
    assert flat.shape == (20, 24, 4)
    with_arm = back.flatten(hidden=True)
    assert not np.allclose(flat[7:11, 10:19], with_arm[7:11, 10:19])


def _ora(tmp_path, stack_xml: str, pngs: dict) -> str:
    path = tmp_path / "x.ora"
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("mimetype", "image/openraster")
        zf.writestr("stack.xml", stack_xml)
        for name, arr in pngs.items():
            import io

            buf = io.BytesIO()
            Image.fromarray(arr).save(buf, "PNG")
            zf.writestr(name, buf.getvalue())
    return path


def test_ora_groups_multiply_down_and_blend_modes_are_reported(tmp_path):
    px = np.full((2, 3, 4), 255, np.uint8)
    xml = (
        '<image w="10" h="8"><stack>'
        '<stack name="g" opacity="0.5" visibility="hidden">'
        '<layer name="top" src="a.png" x="1" y="2" opacity="0.5" composite-op="svg:multiply"/>'
        "</stack>"
        '<layer name="bottom" src="a.png"/>'
        "</stack></image>"
    )
    with pytest.warns(LayerWarning, match="multiply"):
        pic = read_layers(_ora(tmp_path, xml, {"a.png": px}))
    bottom, top = pic.layers
    assert (bottom.name, top.name) == ("bottom", "top")
    assert top.group == ("g",) and not top.visible and top.opacity == 0.25
    assert top.blend == "multiply" and top.offset == (1, 2) and bottom.visible


@pytest.mark.parametrize(
    ("xml", "match"),
    [
        ('<image w="4" h="4"><stack><layer name="a" src="missing.png"/></stack></image>', "src"),
        ('<image w="4"><stack/></image>', "'h'"),
        (
            "<image w='4' h='4'><stack><layer name='a' src='a.png' opacity='2'/></stack></image>",
            "opacity",
        ),
        ("<imag", "XML"),
    ],
)
def test_bad_ora_files_name_what_is_wrong(tmp_path, xml, match):
    path = _ora(tmp_path, xml, {"a.png": np.zeros((2, 2, 4), np.uint8)})
    with pytest.raises(FileFormatError, match=match):
        read_layers(path)


def test_not_a_layered_file(tmp_path):
    (tmp_path / "a.txt").write_text("x")
    with pytest.raises(FileFormatError, match="layered picture"):
        read_layers(tmp_path / "a.txt")
    (tmp_path / "b.ora").write_text("not a zip")
    with pytest.raises(FileFormatError, match="not a zip"):
        read_layers(tmp_path / "b.ora")
    with pytest.raises(FileNotFoundError):
        read_layers(tmp_path / "none.ora")


def test_psd_layers_groups_visibility_and_blend(tmp_path):
    psd_tools = pytest.importorskip("psd_tools")
    from psd_tools.api.layers import Group, PixelLayer
    from psd_tools.constants import BlendMode

    psd = psd_tools.PSDImage.new("RGBA", (30, 20))
    a = (_rgba(6, 7, 5) * 255).astype(np.uint8)
    b = (_rgba(4, 5, 6) * 255).astype(np.uint8)
    psd.append(PixelLayer.frompil(Image.fromarray(a, "RGBA"), psd, "torso", 3, 4))
    group = Group.new(psd, "arms")
    arm = PixelLayer.frompil(Image.fromarray(b, "RGBA"), group, "arm", 8, 9)
    arm.visible = False
    arm.opacity = 128
    arm.blend_mode = BlendMode.MULTIPLY
    group.append(arm)
    psd.append(group)
    psd.save(tmp_path / "c.psd")
    with pytest.warns(LayerWarning, match="multiply"):
        pic = read_layers(tmp_path / "c.psd")
    assert pic.shape == (20, 30)
    torso, arm = pic.layers
    assert (torso.name, torso.offset, torso.visible, torso.group) == ("torso", (4, 3), True, ())
    assert (arm.name, arm.offset, arm.visible, arm.group) == ("arm", (9, 8), False, ("arms",))
    assert arm.opacity == pytest.approx(128 / 255) and arm.blend == "multiply"
    np.testing.assert_allclose(torso.image, a / 255.0, atol=1e-6)
    np.testing.assert_allclose(arm.image, b / 255.0, atol=1e-6)


def test_folder_of_pngs_with_an_order_file(tmp_path):
    a = (_rgba(5, 6, 7) * 255).astype(np.uint8)
    for name in ("back.png", "arm.png", "stray.png"):
        Image.fromarray(a, "RGBA").save(tmp_path / name)
    (tmp_path / "layers.txt").write_text(
        "# bottom first\nback.png\narm.png x=3 y=4 opacity=0.5 hidden group=body/left name='left arm'\n"
    )
    with pytest.warns(LayerWarning, match="stray.png"):
        pic = read_layers(tmp_path)
    back, arm = pic.layers
    assert pic.shape == (9, 9)
    assert (arm.name, arm.offset, arm.visible, arm.opacity, arm.group) == (
        "left arm",
        (3, 4),
        False,
        0.5,
        ("body", "left"),
    )
    np.testing.assert_allclose(back.image, a / 255.0, atol=1e-6)
    (tmp_path / "layers.txt").write_text("back.png\narm.png size=3\n")
    with pytest.raises(FileFormatError, match="line 2: 'size=3'"):
        read_layers(tmp_path)
    (tmp_path / "layers.txt").write_text("nope.png\n")
    with pytest.raises(FileFormatError, match="line 1: 'nope.png' is not a file"):
        read_layers(tmp_path)
    (tmp_path / "layers.txt").unlink()
    with pytest.raises(FileFormatError, match="layers.txt"):
        read_layers(tmp_path)
