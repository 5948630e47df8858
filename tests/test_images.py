"""Image files: modes, bit depths, orientation, atomic writes and every bad case."""

from __future__ import annotations

import io
import shutil
import struct
import subprocess
import zlib

import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

from diffffd._errors import ImageError
from diffffd._io import images
from diffffd._io.images import read_image, write_image


def random_image(shape, seed=0):
    return np.random.default_rng(seed).random(shape)


# --- round trips -------------------------------------------------------------------------------


@pytest.mark.parametrize("shape", [(7, 9), (7, 9, 1), (7, 9, 3), (7, 9, 4)])
@pytest.mark.parametrize("bits", [8, 16])
def test_png_round_trip(tmp_path, shape, bits):
    a = random_image(shape)
    path = write_image(tmp_path / "x.png", a, bits=bits)
    b = read_image(path)
    assert b.dtype == np.float32
    expected_shape = shape[:2] if len(shape) == 2 or shape[2] == 1 else shape
    assert b.shape == expected_shape
    np.testing.assert_allclose(b.reshape(a.shape), a, atol=0.5 / (2**bits - 1) + 1e-7)


def test_exact_levels_round_trip(tmp_path):
    levels = np.arange(256, dtype=np.float64).reshape(16, 16) / 255
    write_image(tmp_path / "a.png", levels)
    np.testing.assert_array_equal(read_image(tmp_path / "a.png"), levels.astype(np.float32))
    levels16 = np.arange(0, 65536, 257, dtype=np.float64).reshape(16, 16) / 65535
    write_image(tmp_path / "b.png", levels16, bits=16)
    np.testing.assert_allclose(read_image(tmp_path / "b.png"), levels16, atol=1e-7)


@pytest.mark.parametrize("suffix", [".jpg", ".tif", ".bmp", ".webp"])
def test_other_formats(tmp_path, suffix):
    yy, xx = np.mgrid[0:16, 0:24]
    a = np.stack([xx / 23, yy / 15, 0.5 + 0 * xx], -1)  # smooth: JPEG keeps it closely
    b = read_image(write_image(tmp_path / f"x{suffix}", a))
    assert b.shape == a.shape
    np.testing.assert_allclose(b, a, atol=0.05 if suffix in (".jpg", ".webp") else 0.5 / 255)


def test_jax_array_input(tmp_path):
    a = jnp.linspace(0.0, 1.0, 12).reshape(3, 4)
    b = read_image(write_image(tmp_path / "j.png", a))
    np.testing.assert_allclose(b, np.asarray(a), atol=0.5 / 255)


# --- modes read through Pillow -----------------------------------------------------------------


def save(tmp_path, im, name, **kwargs):
    path = tmp_path / name
    im.save(path, **kwargs)
    return path


def test_palette_images(tmp_path):
    rgb = (random_image((6, 8, 3)) * 255).astype(np.uint8)
    im = Image.fromarray(rgb).convert("P", palette=Image.Palette.ADAPTIVE, colors=16)
    expected = np.asarray(im.convert("RGB")) / 255
    got = read_image(save(tmp_path, im, "p.png"))
    assert got.shape == (6, 8, 3)
    np.testing.assert_allclose(got, expected, atol=1e-7)
    im.info["transparency"] = 0
    got = read_image(save(tmp_path, im, "pt.png", transparency=0))
    assert got.shape == (6, 8, 4)
    idx = np.asarray(im)
    np.testing.assert_array_equal(got[..., 3] == 0, idx == 0)


def test_gray_alpha_bilevel_and_cmyk(tmp_path):
    la = (random_image((5, 6, 2)) * 255).astype(np.uint8)
    got = read_image(save(tmp_path, Image.fromarray(la, mode="LA"), "la.png"))
    assert got.shape == (5, 6, 4)
    np.testing.assert_allclose(got[..., 0], la[..., 0] / 255, atol=1e-7)
    np.testing.assert_allclose(got[..., 2], la[..., 0] / 255, atol=1e-7)
    np.testing.assert_allclose(got[..., 3], la[..., 1] / 255, atol=1e-7)

    bw = Image.fromarray(random_image((5, 6)) > 0.5)
    got = read_image(save(tmp_path, bw, "bw.png"))
    assert got.shape == (5, 6) and set(np.unique(got)) <= {0.0, 1.0}

    cmyk = Image.new("CMYK", (6, 5), (0, 255, 255, 0))  # red
    got = read_image(save(tmp_path, cmyk, "c.jpg"))
    assert got.shape == (5, 6, 3)
    np.testing.assert_allclose(got[2, 3], [1.0, 0.0, 0.0], atol=0.05)


def test_16bit_gray_via_pillow(tmp_path):
    a = (random_image((5, 7)) * 65535).astype(np.uint16)
    got = read_image(save(tmp_path, Image.fromarray(a), "g16.png"))
    np.testing.assert_allclose(got, a / 65535, atol=1e-7)


def exif_with_orientation(value):
    exif = Image.Exif()
    exif[0x0112] = value
    return exif.tobytes()


@pytest.mark.parametrize("orientation", [1, 3, 6, 8])
def test_exif_orientation_pillow(tmp_path, orientation):
    a = (random_image((4, 6, 3)) * 255).astype(np.uint8)
    path = save(tmp_path, Image.fromarray(a), "o.png", exif=exif_with_orientation(orientation))
    expected = np.asarray(ImageOpsTranspose(Image.open(path))) / 255
    got = read_image(path)
    np.testing.assert_allclose(got, expected, atol=1e-7)
    if orientation in (6, 8):
        assert got.shape == (6, 4, 3)
        # 6: rotate 90 degrees clockwise to view: the top-left pixel goes to the top right.
        corner = got[0, -1] if orientation == 6 else got[-1, 0]
        np.testing.assert_allclose(corner, a[0, 0] / 255, atol=1e-7)


def ImageOpsTranspose(im):
    from PIL import ImageOps

    return ImageOps.exif_transpose(im)


# --- 16-bit colour PNG decoder -----------------------------------------------------------------


def png16(a, *, interlace=False, extra_chunks=()):
    """A 16-bit PNG written independently of diffffd (filter None, optional Adam7)."""
    h, w, c = a.shape
    colour = {3: 2, 4: 6, 2: 4}[c]
    data = a.astype(">u2")
    if interlace:
        parts = []
        for x0, y0, dx, dy in images._ADAM7:
            sub = data[y0::dy, x0::dx]
            if sub.size:
                rows = sub.reshape(sub.shape[0], -1).view(np.uint8)
                parts.append(np.concatenate([np.zeros((len(rows), 1), np.uint8), rows], 1))
        raw = b"".join(p.tobytes() for p in parts)
    else:
        rows = data.reshape(h, -1).view(np.uint8)
        raw = np.concatenate([np.zeros((h, 1), np.uint8), rows], 1).tobytes()

    def chunk(kind, body):
        return (
            struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))
        )

    ihdr = struct.pack(">IIBBBBB", w, h, 16, colour, 0, 0, int(interlace))
    out = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr)
    for kind, body in extra_chunks:
        out += chunk(kind, body)
    return out + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b"")


@pytest.mark.parametrize("channels", [2, 3, 4])
@pytest.mark.parametrize("interlace", [False, True])
def test_png16_decoder(tmp_path, channels, interlace):
    a = (random_image((11, 13, channels)) * 65535).astype(np.uint16)
    path = tmp_path / "c16.png"
    path.write_bytes(png16(a, interlace=interlace))
    got = read_image(path)
    if channels == 2:
        expected = np.concatenate([a[..., :1]] * 3 + [a[..., 1:]], -1) / 65535
    else:
        expected = a / 65535
    np.testing.assert_allclose(got, expected, atol=1e-7)


FFMPEG = None
try:  # an independent encoder with every PNG filter type
    import imageio_ffmpeg

    FFMPEG = imageio_ffmpeg.get_ffmpeg_exe()
except Exception:  # noqa: BLE001
    FFMPEG = shutil.which("ffmpeg")


@pytest.mark.skipif(FFMPEG is None, reason="ffmpeg not available")
@pytest.mark.parametrize("pred", ["sub", "up", "avg", "paeth", "mixed"])
def test_png16_decoder_all_filters(tmp_path, pred):
    a = (random_image((9, 10, 3), seed=3) * 65535).astype(np.uint16)
    a[:, :5] //= 7  # some structure so the filters differ
    path = tmp_path / f"{pred}.png"
    cmd = [FFMPEG, "-v", "error", "-f", "rawvideo", "-pix_fmt", "rgb48be", "-s", "10x9"]
    cmd += ["-i", "-", "-pred", pred, "-frames:v", "1", "-y", str(path)]
    subprocess.run(cmd, input=a.astype(">u2").tobytes(), check=True, timeout=60)
    np.testing.assert_allclose(read_image(path), a / 65535, atol=1e-7)


def test_png16_exif_orientation(tmp_path):
    a = (random_image((4, 6, 3)) * 65535).astype(np.uint16)
    path = tmp_path / "o16.png"
    path.write_bytes(png16(a, extra_chunks=[(b"eXIf", exif_with_orientation(6)[6:])]))
    got = read_image(path)
    assert got.shape == (6, 4, 3)
    np.testing.assert_allclose(got[0, -1], a[0, 0] / 65535, atol=1e-7)


# --- bad files ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def good_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("good")
    a = random_image((40, 50, 3), seed=5)
    return {
        "png": write_image(d / "a.png", a).read_bytes(),
        "jpg": write_image(d / "a.jpg", a).read_bytes(),
        "png16": write_image(d / "a16.png", a, bits=16).read_bytes(),
    }


@pytest.mark.parametrize("kind", ["png", "jpg", "png16"])
@pytest.mark.parametrize("keep", [0.3, 0.6, 0.9])
def test_truncated_files(tmp_path, good_files, kind, keep):
    data = good_files[kind]
    path = tmp_path / f"t.{kind[:3]}"
    path.write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(ImageError, match="truncated|corrupt"):
        read_image(path)


@pytest.mark.parametrize(
    "payload", [b"", b"not an image at all", b"\x89PNG\r\n\x1a\n" + b"\0" * 40]
)
def test_corrupt_files(tmp_path, payload):
    path = tmp_path / "c.png"
    path.write_bytes(payload)
    with pytest.raises(ImageError):
        read_image(path)


def test_corrupt_png16_crc(tmp_path, good_files):
    data = bytearray(good_files["png16"])
    data[-20] ^= 0xFF  # inside the IDAT chunk
    path = tmp_path / "crc.png"
    path.write_bytes(bytes(data))
    with pytest.raises(ImageError, match="corrupt"):
        read_image(path)


def header_only_png(w, h, depth=8, colour=2):
    ihdr = struct.pack(">IIBBBBB", w, h, depth, colour, 0, 0, 0)
    crc = struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    idat = zlib.compress(b"\0" * 100)
    body = (
        struct.pack(">I", len(idat))
        + b"IDAT"
        + idat
        + struct.pack(">I", zlib.crc32(b"IDAT" + idat))
    )
    end = struct.pack(">I", 0) + b"IEND" + struct.pack(">I", zlib.crc32(b"IEND"))
    return b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + b"IHDR" + ihdr + crc + body + end


@pytest.mark.parametrize(
    "w, h, depth", [(10_000, 10_000, 8), (30_000, 30_000, 8), (12_000, 12_000, 16)]
)
def test_decompression_bomb(tmp_path, w, h, depth):
    path = tmp_path / "bomb.png"
    path.write_bytes(header_only_png(w, h, depth))
    with pytest.raises(ImageError, match="decompression bomb"):
        read_image(path)


def test_max_pixels_argument(tmp_path, good_files):
    path = tmp_path / "a.png"
    path.write_bytes(good_files["png"])
    with pytest.raises(ImageError, match="max_pixels=1000"):
        read_image(path, max_pixels=1000)
    assert read_image(path, max_pixels=None).shape == (40, 50, 3)


def test_missing_file_and_folder(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_image(tmp_path / "nope.png")
    with pytest.raises(ImageError, match="folder"):
        read_image(tmp_path)


# --- bad writes and atomicity ------------------------------------------------------------------


@pytest.mark.parametrize(
    "image, kwargs, match",
    [
        (np.zeros((3, 4, 5, 6)), {}, "shape"),
        (np.zeros((3, 4, 2)), {}, "shape"),
        (np.zeros((0, 4)), {}, "shape"),
        (np.full((3, 4), np.nan), {}, "NaN"),
        (np.array([[0.0, np.inf]]), {}, "NaN"),
        (np.full((3, 4), 1.5), {}, r"\[0, 1\]"),
        (np.full((3, 4), -0.01), {}, r"\[0, 1\]"),
        (np.zeros((3, 4), dtype=complex), {}, "dtype"),
        (np.zeros((3, 4)), {"bits": 12}, "bits"),
        ("not an image", {}, "shape|dtype"),
    ],
)
def test_bad_writes(tmp_path, image, kwargs, match):
    with pytest.raises(ImageError, match=match):
        write_image(tmp_path / "x.png", image, **kwargs)
    assert list(tmp_path.iterdir()) == []


def test_bad_format_combinations(tmp_path):
    with pytest.raises(ImageError, match="16-bit"):
        write_image(tmp_path / "x.jpg", np.zeros((3, 4)), bits=16)
    with pytest.raises(ImageError, match="alpha"):
        write_image(tmp_path / "x.jpg", np.zeros((3, 4, 4)))
    with pytest.raises(ImageError, match="suffix"):
        write_image(tmp_path / "x.xyz", np.zeros((3, 4)))
    with pytest.raises(ImageError, match="folder"):
        write_image(tmp_path / "missing" / "x.png", np.zeros((3, 4)))
    assert list(tmp_path.iterdir()) == []


def test_rounding_tolerance(tmp_path):
    a = np.array([[1.0 + 1e-7, -1e-8]])
    np.testing.assert_array_equal(read_image(write_image(tmp_path / "r.png", a)), [[1.0, 0.0]])


def test_atomic_write_leaves_old_file(tmp_path, monkeypatch):
    path = tmp_path / "keep.png"
    write_image(path, np.zeros((4, 4)))
    before = path.read_bytes()

    def broken(fh, *args, **kwargs):
        fh.write(b"half an image")
        raise OSError("disk full")

    monkeypatch.setattr(images, "_save_pillow", broken)
    with pytest.raises(OSError, match="disk full"):
        write_image(path, np.ones((4, 4)))
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.png"]


def test_written_png_is_standard(tmp_path):
    """Files we write are read identically by Pillow (8-bit) and are valid PNGs (16-bit)."""
    a = random_image((5, 6, 3))
    write_image(tmp_path / "a.png", a)
    np.testing.assert_array_equal(np.asarray(Image.open(tmp_path / "a.png")), np.round(a * 255))
    write_image(tmp_path / "b.png", a, bits=16)
    with Image.open(tmp_path / "b.png") as im:
        im.load()  # Pillow decodes it (to 8 bits) without complaint
        assert im.size == (6, 5)
    raw = io.BytesIO((tmp_path / "b.png").read_bytes())
    assert raw.read(8) == b"\x89PNG\r\n\x1a\n"
