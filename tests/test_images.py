"""Image loading for reconstruction: formats real photos come in, broken files, and recentring."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch
from helpers import bomb_png
from PIL import Image

from aonet.errors import AonetError
from aonet.images import load_image, mask_box, open_image, prepare_image


def object_photo(w: int = 300, h: int = 200, box=(30, 40, 110, 160), colour=(200, 30, 30)) -> np.ndarray:
    """(h, w, 3) uint8: white background with one solid rectangle (left, top, right, bottom)."""
    a = np.full((h, w, 3), 255, np.uint8)
    left, top, right, bottom = box
    a[top:bottom, left:right] = colour
    return a


def object_box(t: torch.Tensor) -> tuple[int, int, int, int]:
    """Box of the non-white pixels of a (3, S, S) tensor in [0, 1]."""
    return mask_box((t < 0.9).any(dim=0).numpy())


def save(img: Image.Image, path, **kw):
    img.save(path, **kw)
    return path


# ---------------------------------------------------------------------------------------------- framing


def test_recentres_object_to_foreground_ratio(tmp_path):
    path = save(Image.fromarray(object_photo()), tmp_path / "photo.png")
    t = load_image(path, size=128, foreground_ratio=0.5)
    assert t.shape == (3, 128, 128) and t.dtype == torch.float32
    assert 0.0 <= float(t.min()) and float(t.max()) <= 1.0
    left, top, right, bottom = object_box(t)
    assert abs((bottom - top) - 64) <= 2  # longest side (120 px tall) -> 0.5 * 128
    assert abs((left + right) / 2 - 64) <= 2 and abs((top + bottom) / 2 - 64) <= 2
    assert np.allclose(t[:, 0, 0].numpy(), 1.0)  # white background
    assert np.allclose(t[:, 64, 64].numpy(), np.array([200, 30, 30]) / 255, atol=0.02)


def test_keep_framing_only_pads_to_square():
    t = load_image(object_photo(), size=150, foreground_ratio=None)
    left, top, right, bottom = object_box(t)
    # 300x200 padded to 300x300 (50 px on top), scaled by 0.5
    assert (abs(left - 15) <= 1, abs(top - 45) <= 1, abs(bottom - 105) <= 1) == (True, True, True)


def test_plain_non_white_background_becomes_white():
    a = object_photo()
    a[np.all(a == 255, axis=2)] = (90, 140, 90)
    image, info = prepare_image(a, size=64)
    assert info.background == "plain" and any("replaced" in n for n in info.notes)
    assert np.all(np.asarray(image)[0, 0] == 255)


def test_cluttered_photo_uses_whole_image():
    rng = np.random.default_rng(0)
    noisy = rng.integers(0, 256, (120, 90, 3), dtype=np.uint8)
    image, info = prepare_image(noisy, size=64)
    assert info.background == "none" and info.box is None and image.size == (64, 64)


# ---------------------------------------------------------------------------------------------- formats


@pytest.mark.parametrize("mode", ["RGBA", "LA", "P"])
def test_transparency_composited_on_white(tmp_path, mode):
    rgba = np.zeros((100, 100, 4), np.uint8)  # fully transparent black background
    rgba[20:50, 10:80] = (20, 20, 200, 255)
    img = Image.fromarray(rgba, "RGBA")
    if mode == "LA":
        img = img.convert("LA")
    elif mode == "P":
        img = img.convert("P", palette=Image.Palette.ADAPTIVE, colors=8)
        # mark the palette entry of the background as transparent
        img.info["transparency"] = img.getpixel((0, 0))
    path = save(
        img,
        tmp_path / f"alpha_{mode}.png",
        **({"transparency": img.info["transparency"]} if mode == "P" else {}),
    )
    image, info = prepare_image(path, size=100, foreground_ratio=0.7)
    assert info.background == "alpha" and info.mode == mode
    out = np.asarray(image)
    assert np.all(out[0, 0] == 255) and np.all(out[-1, -1] == 255)  # background white, not black
    left, top, right, bottom = mask_box(np.any(out < 230, axis=2))
    assert abs((right - left) - 70) <= 2  # 70 px wide object -> 0.7 * 100


def test_cmyk_jpeg_converted(tmp_path):
    path = save(Image.fromarray(object_photo()).convert("CMYK"), tmp_path / "cmyk.jpg", quality=95)
    image, info = prepare_image(path, size=64)
    assert info.mode == "CMYK" and image.mode == "RGB"
    centre = np.asarray(image)[32, 32].astype(int)
    assert np.abs(centre - [200, 30, 30]).max() < 30


def test_16_bit_grayscale(tmp_path):
    a = np.full((64, 64), 65535, np.uint16)
    a[16:48, 16:48] = 16384  # a quarter of full scale
    path = save(Image.fromarray(a), tmp_path / "gray16.png")
    rgba, info, _ = open_image(path)
    assert info.mode.startswith("I")  # "I;16" (or "I" in older Pillow)
    px = np.asarray(rgba)
    assert np.all(px[0, 0, :3] == 255) and abs(int(px[32, 32, 0]) - 64) <= 1


def test_32_bit_int_and_float_modes():
    i32 = Image.fromarray(np.full((32, 32), 1000, np.int32), mode="I")
    f32 = Image.fromarray(np.full((32, 32), 0.5, np.float32), mode="F")
    assert abs(int(np.asarray(open_image(i32)[0])[0, 0, 0]) - round(1000 / 65535 * 255)) <= 1
    assert abs(int(np.asarray(open_image(f32)[0])[0, 0, 0]) - 128) <= 1


def test_grayscale_and_palette(tmp_path):
    gray = save(Image.fromarray(object_photo()).convert("L"), tmp_path / "gray.png")
    pal = save(Image.fromarray(object_photo()).convert("P"), tmp_path / "pal.gif")
    for path in (gray, pal):
        t = load_image(path, size=32)
        assert t.shape == (3, 32, 32)


def test_exif_orientation_applied(tmp_path):
    # stored landscape 300x200 with the object on the left; EXIF 6 = display rotated 90 degrees clockwise
    img = Image.fromarray(object_photo(box=(10, 40, 60, 160)))
    exif = Image.Exif()
    exif[0x0112] = 6
    path = save(img, tmp_path / "rotated.jpg", exif=exif.tobytes(), quality=95)
    rgba, info, _ = open_image(path)
    assert info.original_size == (200, 300)  # upright: portrait
    box = mask_box(np.any(np.asarray(rgba)[..., :3] < 200, axis=2))
    assert box[1] < 20  # the object's left edge became the top


def test_array_and_tensor_inputs():
    a = object_photo()
    from_uint8 = load_image(a, size=48)
    from_float = load_image(a.astype(np.float32) / 255, size=48)
    from_tensor = load_image(torch.from_numpy(a).permute(2, 0, 1).float() / 255, size=48)
    from_pil = load_image(Image.fromarray(a), size=48)
    for t in (from_float, from_tensor, from_pil):
        assert torch.allclose(t, from_uint8, atol=1 / 255 + 1e-6)
    with pytest.raises(AonetError, match=r"\[0, 1\]"):
        load_image(a.astype(np.float32), size=48)
    with pytest.raises(AonetError, match="shape"):
        load_image(np.zeros((5, 32, 32), np.uint8))


# ---------------------------------------------------------------------------------------------- broken input


def test_broken_files_name_the_file(tmp_path):
    good = tmp_path / "good.png"
    Image.fromarray(object_photo()).save(good)
    data = good.read_bytes()
    cases = {
        "text.png": (b"this is not an image\n", "not an image"),
        "zero.jpg": (b"", "empty file"),
        "truncated.png": (data[: len(data) // 2], "truncated|corrupt"),
        "bomb.png": (bomb_png(), "decompression bomb"),
    }
    for name, (content, pattern) in cases.items():
        path = tmp_path / name
        path.write_bytes(content)
        with pytest.raises(AonetError, match=pattern) as info:
            load_image(path)
        assert name in str(info.value)
    with pytest.raises(FileNotFoundError, match="missing.png"):
        load_image(tmp_path / "missing.png")
    with pytest.raises(AonetError, match="folder"):
        load_image(tmp_path)


def test_tiny_and_oversized(tmp_path):
    one = save(Image.new("RGB", (1, 1), "red"), tmp_path / "one.png")
    with pytest.raises(AonetError, match=r"one\.png: 1x1 pixels is too small"):
        load_image(one)
    big = save(Image.new("RGB", (100, 100)), tmp_path / "big.png")
    with pytest.raises(AonetError, match="decompression-bomb guard"):
        load_image(big, max_pixels=5000)


def test_truncated_jpeg(tmp_path):
    buf = io.BytesIO()
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (256, 256, 3), dtype=np.uint8)).save(
        buf, "JPEG"
    )
    path = tmp_path / "cut.jpg"
    path.write_bytes(buf.getvalue()[:2000])
    with pytest.raises(AonetError, match=r"cut\.jpg: truncated"):
        load_image(path)


def test_animated_gif_refused_or_first_frame(tmp_path):
    frames = [Image.fromarray(object_photo(colour=c)).convert("P") for c in ((200, 0, 0), (0, 0, 200))]
    path = tmp_path / "anim.gif"
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=100, loop=0)
    with pytest.raises(AonetError, match=r"anim\.gif: animated image with 2 frames"):
        load_image(path)
    image, info = prepare_image(path, size=64, first_frame=True)
    assert "first frame" in info.notes[0]
    r, g, b = np.asarray(image)[32, 32].astype(int)
    assert r > 150 and b < 80  # the first (red) frame


def test_background_removal_never_downloads(tmp_path, monkeypatch):
    monkeypatch.setenv("U2NET_HOME", str(tmp_path / "no-models"))
    with pytest.raises(AonetError, match="rembg"):
        prepare_image(object_photo(), background="remove")
