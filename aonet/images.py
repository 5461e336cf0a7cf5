"""Input images for reconstruction: robust loading of real photos and recentring to the training framing.

`load_image(source, size=224)` accepts a path, bytes, a PIL image, a numpy array or a tensor and returns a
(3, size, size) float32 tensor in [0, 1] framed like the training renders: the object centred on a white
background, its longest side `foreground_ratio` of the image side. On the way it applies the EXIF orientation,
composites transparency on white, converts grayscale / palette / CMYK / 16-bit / float images to 8-bit RGB and
refuses what cannot be a photo of an object (not an image, truncated, empty, tiny, decompression bombs, animated
images unless `first_frame=True`) with an `AonetError` that names the file. Background removal (`rembg` with an
already-downloaded model) is an optional extra; nothing is ever downloaded here.
"""

from __future__ import annotations

import io
import logging
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from PIL import Image, ImageOps

from aonet.errors import AonetError

log = logging.getLogger(__name__)

ImageSource = str | os.PathLike | bytes | Image.Image | np.ndarray | Any
"""A path, encoded file bytes, a PIL image, a numpy array (H, W[, C]) or a torch tensor (C, H, W)."""

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".gif", ".tif", ".tiff", ".webp", ".ppm", ".pgm", ".pbm")
"""File suffixes picked up when a folder or a glob is given to the CLI."""

DEFAULT_FOREGROUND_RATIO = 0.8
"""Longest side of the object's box over the image side in the Choy-style training renders: the synthetic set's
views have a median of 0.81 (10th-90th percentile 0.66-0.88, measured over 13 categories x 6 views)."""

MAX_PIXELS = 64_000_000
"""Largest image accepted (width x height); bigger files are refused before decoding (decompression bombs)."""

MIN_SIDE = 16
"""Smallest accepted width or height in pixels."""

WHITE = 255


@dataclass
class ImageInfo:
    """What `prepare_image` did to one input (for logs and the demo)."""

    name: str
    original_size: tuple[int, int]
    """(width, height) after EXIF orientation."""
    mode: str
    """The Pillow mode the file was decoded as (e.g. "RGBA", "CMYK", "I;16")."""
    background: Literal["alpha", "removed", "plain", "none"] = "none"
    """How the object was found: the alpha channel, background removal, a plain border colour, or not at all
    (the whole image is used, padded to a square)."""
    box: tuple[int, int, int, int] | None = None
    """Object bounding box (left, top, right, bottom) in the oriented image, if one was found."""
    notes: list[str] = field(default_factory=list)


# ------------------------------------------------------------------------------------------------- decoding


def _name(source: Any, name: str | None) -> str:
    if name:
        return name
    if isinstance(source, (str, os.PathLike)):
        return str(source)
    return f"<{type(source).__name__}>"


def _open_file(source: str | os.PathLike | bytes, name: str, max_pixels: int) -> Image.Image:
    """Open and fully decode an image file, or raise AonetError naming it."""
    if isinstance(source, bytes):
        data = source
    else:
        path = Path(source)
        if not path.exists():
            raise FileNotFoundError(f"{name}: no such file")
        if path.is_dir():
            raise AonetError(f"{name}: is a folder, not an image")
        data = path.read_bytes()
    if not data:
        raise AonetError(f"{name}: empty file (0 bytes)")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            image = Image.open(io.BytesIO(data))
    except (Image.DecompressionBombError, Image.DecompressionBombWarning) as exc:
        raise AonetError(f"{name}: refused as a possible decompression bomb ({exc})") from None
    except Image.UnidentifiedImageError:
        raise AonetError(f"{name}: not an image file Pillow can read ({len(data)} bytes)") from None
    except (OSError, SyntaxError, ValueError) as exc:
        raise AonetError(f"{name}: cannot read image header ({exc})") from None
    width, height = image.size
    if width * height > max_pixels:
        raise AonetError(
            f"{name}: {width}x{height} pixels ({width * height / 1e6:.0f} Mpx) is over the limit of "
            f"{max_pixels / 1e6:.0f} Mpx (decompression-bomb guard); downscale it first"
        )
    image.info["aonet_frames"] = getattr(image, "n_frames", 1)
    if image.format == "JPEG":  # decode big photos at a reduced scale (>= 1024 px): much faster, same framing
        image.draft(None, (1024, 1024))
    try:
        image.load()
    except (OSError, SyntaxError, ValueError, EOFError) as exc:
        raise AonetError(f"{name}: truncated or corrupt image data ({exc})") from None
    return image


def _from_array(array: np.ndarray, name: str) -> Image.Image:
    """numpy (H, W), (H, W, 1|3|4) uint8 / uint16 / bool / float-in-[0, 1] -> PIL image (L, RGB or RGBA)."""
    a = np.asarray(array)
    if a.ndim == 3 and a.shape[-1] == 1:
        a = a[..., 0]
    if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[-1] not in (3, 4)):
        raise AonetError(f"{name}: expected an (H, W), (H, W, 3) or (H, W, 4) array, got shape {a.shape}")
    if a.dtype == bool:
        a = a.astype(np.uint8) * 255
    elif a.dtype == np.uint16:
        a = (a.astype(np.float32) / 65535.0 * 255.0 + 0.5).astype(np.uint8)
    elif np.issubdtype(a.dtype, np.floating):
        if not np.isfinite(a).all():
            raise AonetError(f"{name}: float image contains NaN or infinity")
        lo, hi = float(a.min()), float(a.max())
        if lo < -1e-3 or hi > 1 + 1e-3:
            raise AonetError(f"{name}: float image values must be in [0, 1], got [{lo:.3g}, {hi:.3g}]")
        a = (np.clip(a, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    elif a.dtype != np.uint8:
        raise AonetError(f"{name}: unsupported array dtype {a.dtype} (use uint8, uint16 or float in [0, 1])")
    mode = {2: "L", 3: "RGB", 4: "RGBA"}[a.shape[-1] if a.ndim == 3 else 2]
    return Image.fromarray(np.ascontiguousarray(a), mode=mode)


def _from_tensor(tensor: Any, name: str) -> Image.Image:
    """torch (C, H, W) or (1, C, H, W) with C in {1, 3, 4}, float in [0, 1] or uint8 -> PIL image."""
    t = tensor.detach().cpu()
    if t.ndim == 4 and t.shape[0] == 1:
        t = t[0]
    if t.ndim != 3 or t.shape[0] not in (1, 3, 4):
        raise AonetError(f"{name}: expected a (C, H, W) tensor with C in 1, 3, 4, got {tuple(t.shape)}")
    if t.is_floating_point():
        t = t.float()
    return _from_array(t.permute(1, 2, 0).numpy(), name)


def _high_bit_to_8bit(image: Image.Image) -> Image.Image:
    """Pillow modes I;16*, I (32-bit int) and F (float) -> 8-bit L, scaled by the range they use."""
    a = np.asarray(image, dtype=np.float64)
    if image.mode.startswith("I;16"):
        scale = 65535.0
    elif image.mode == "F" and a.size and float(a.max()) <= 1.0:
        scale = 1.0
    else:  # "I" (Pillow's 16-bit PNG mode in older versions) or "F" in 0..255 / 0..65535
        hi = float(a.max()) if a.size else 0.0
        scale = 255.0 if hi <= 255 else 65535.0 if hi <= 65535 else hi
    return Image.fromarray((np.clip(a / scale, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8), mode="L")


def _to_srgb(image: Image.Image) -> Image.Image:
    """Apply an embedded ICC profile (e.g. of a CMYK JPEG) to get sRGB; Pillow's plain conversion if that fails."""
    icc = image.info.get("icc_profile")
    if icc and image.mode in ("RGB", "CMYK"):
        try:
            from PIL import ImageCms

            src = ImageCms.ImageCmsProfile(io.BytesIO(icc))
            return ImageCms.profileToProfile(image, src, ImageCms.createProfile("sRGB"), outputMode="RGB")
        except Exception:  # a broken or unsupported profile: fall back to Pillow's formula
            pass
    return image.convert("RGB")


def to_rgba(image: Image.Image) -> tuple[Image.Image, bool]:
    """Any Pillow mode -> (RGBA image, whether it had real transparency). 8 bits per channel."""
    mode = image.mode
    if mode in ("I", "F") or mode.startswith("I;16"):
        image = _high_bit_to_8bit(image)
        mode = "L"
    has_alpha = mode in ("RGBA", "LA", "La", "RGBa", "PA") or (
        mode in ("P", "L", "RGB") and "transparency" in image.info
    )
    if has_alpha:
        rgba = image.convert("RGBA")
        has_alpha = bool(np.asarray(rgba)[..., 3].min() < 255)
        return rgba, has_alpha
    rgb = _to_srgb(image) if mode in ("RGB", "CMYK") else image.convert("RGB")
    return rgb.convert("RGBA"), False


def open_image(
    source: ImageSource, *, name: str | None = None, max_pixels: int = MAX_PIXELS, first_frame: bool = False
) -> tuple[Image.Image, ImageInfo, bool]:
    """Decode any supported input to an upright 8-bit RGBA image.

    Args:
        source: a path, file bytes, a PIL image, a numpy array (H, W[, 1|3|4]) of uint8, uint16 or float in
            [0, 1], or a torch tensor (C, H, W) with C in {1, 3, 4}.
        name: how errors refer to the input (default: the path, or the type).
        max_pixels: refuse larger images before decoding them.
        first_frame: accept animated images (GIF, APNG, WebP) by taking their first frame; by default they are
            refused, since a reconstruction needs one still view.

    Returns:
        (RGBA image after EXIF orientation, ImageInfo, whether the alpha channel carries transparency).

    Raises:
        AonetError: naming the input, for anything that is not one readable still image of at least
            MIN_SIDE x MIN_SIDE pixels. FileNotFoundError for a missing path.
    """
    label = _name(source, name)
    if isinstance(source, (str, os.PathLike, bytes)):
        image = _open_file(source, label, max_pixels)
    elif isinstance(source, Image.Image):
        image = source
        if image.width * image.height > max_pixels:
            raise AonetError(
                f"{label}: {image.width}x{image.height} pixels is over the {max_pixels / 1e6:.0f} Mpx limit"
            )
    elif isinstance(source, np.ndarray):
        image = _from_array(source, label)
    elif type(source).__module__.startswith("torch"):
        image = _from_tensor(source, label)
    else:
        raise AonetError(f"{label}: unsupported image input of type {type(source).__name__}")

    frames = image.info.get("aonet_frames", getattr(image, "n_frames", 1))
    notes = []
    if frames > 1:
        if not first_frame:
            raise AonetError(
                f"{label}: animated image with {frames} frames; save one frame as PNG/JPEG "
                "(or pass first_frame=True / --first-frame to use the first)"
            )
        image.seek(0)
        notes.append(f"animated ({frames} frames): used the first frame")
    try:
        image = ImageOps.exif_transpose(image)
    except Exception as exc:  # malformed EXIF: keep the stored orientation
        notes.append(f"ignored unreadable EXIF orientation ({exc})")
    mode = image.mode
    if min(image.size) < MIN_SIDE:
        raise AonetError(
            f"{label}: {image.width}x{image.height} pixels is too small (need at least "
            f"{MIN_SIDE} px per side)"
        )
    try:
        rgba, has_alpha = to_rgba(image)
    except (OSError, ValueError) as exc:
        raise AonetError(f"{label}: cannot convert mode {mode} to RGB ({exc})") from None
    return rgba, ImageInfo(name=label, original_size=rgba.size, mode=mode, notes=notes), has_alpha


# ------------------------------------------------------------------------------------------------- framing


def composite_on_white(rgba: np.ndarray) -> np.ndarray:
    """(H, W, 4) uint8 RGBA -> (H, W, 3) uint8 RGB composited over white."""
    alpha = rgba[..., 3:4].astype(np.float32) / 255.0
    rgb = rgba[..., :3].astype(np.float32) * alpha + WHITE * (1.0 - alpha)
    return (rgb + 0.5).astype(np.uint8)


def plain_background_mask(
    rgb: np.ndarray, *, tolerance: int = 24, border_fraction: float = 0.9
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Foreground mask of an image whose border is one plain colour (e.g. a product photo on white).

    The background colour is the median of the 1-pixel border; it counts as plain when at least
    `border_fraction` of the border pixels are within `tolerance` (per channel, 0-255) of it.

    Args:
        rgb: (H, W, 3) uint8.

    Returns:
        (mask (H, W) bool, True on the object; background colour (3,) uint8), or (None, None) when the border
        is not plain.
    """
    border = np.concatenate([rgb[0], rgb[-1], rgb[:, 0], rgb[:, -1]]).astype(np.int16)  # (2W + 2H, 3)
    colour = np.median(border, axis=0)
    close = np.abs(border - colour).max(axis=1) <= tolerance
    if close.mean() < border_fraction:
        return None, None
    mask = np.abs(rgb.astype(np.int16) - colour).max(axis=2) > tolerance
    return mask, colour.astype(np.uint8)


def mask_box(mask: np.ndarray, *, min_fraction: float = 0.002) -> tuple[int, int, int, int] | None:
    """Bounding box (left, top, right, bottom; right/bottom exclusive) of a mask, ignoring sparse noise.

    Rows and columns count as occupied when more than `min_fraction` of their pixels (at least 1) are set, so
    isolated specks (JPEG noise, dust) do not stretch the box. None when nothing is set.
    """
    h, w = mask.shape
    rows = np.flatnonzero(mask.sum(axis=1) > max(1, min_fraction * w) - 1e-9)
    cols = np.flatnonzero(mask.sum(axis=0) > max(1, min_fraction * h) - 1e-9)
    if len(rows) == 0 or len(cols) == 0:
        return None
    return int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1


def frame_object(
    rgb: np.ndarray, box: tuple[int, int, int, int] | None, size: int, foreground_ratio: float | None
) -> Image.Image:
    """Crop the object's box, pad it square on white so its longest side is `foreground_ratio` of the side,
    and resize to `size` x `size`. With no box (or foreground_ratio None) the whole image is padded square.

    Args:
        rgb: (H, W, 3) uint8 on a white background (outside the object).
        box: (left, top, right, bottom) or None.
        size: output side in pixels.
        foreground_ratio: in (0, 1], or None to keep the framing of the input.
    """
    h, w = rgb.shape[:2]
    if box is None or foreground_ratio is None:
        left, top, right, bottom = 0, 0, w, h
        ratio = 1.0
    else:
        left, top, right, bottom = box
        ratio = foreground_ratio
    crop = rgb[top:bottom, left:right]
    ch, cw = crop.shape[:2]
    side = max(int(round(max(ch, cw) / ratio)), 1)
    canvas = np.full((side, side, 3), WHITE, dtype=np.uint8)
    y0, x0 = (side - ch) // 2, (side - cw) // 2
    canvas[y0 : y0 + ch, x0 : x0 + cw] = crop[: side - y0, : side - x0]
    return Image.fromarray(canvas).resize(
        (size, size), Image.Resampling.LANCZOS if side > size else Image.Resampling.BICUBIC
    )


def remove_background(rgb: Image.Image, model: str = "u2net") -> np.ndarray:
    """Alpha matte (H, W) uint8 from `rembg` with a model that is already on disk; never downloads.

    Raises:
        AonetError: rembg is not installed or its model file is not in $U2NET_HOME (default ~/.u2net).
    """
    try:
        import rembg  # optional extra
    except ImportError:
        raise AonetError("background removal needs the optional package rembg (pip install rembg)") from None
    home = Path(os.environ.get("U2NET_HOME", Path.home() / ".u2net")).expanduser()
    weights = home / f"{model}.onnx"
    if not weights.is_file():
        raise AonetError(
            f"background removal: no local rembg model at {weights} (aonet never downloads one; "
            "put the .onnx file there or set U2NET_HOME)"
        )
    session = rembg.new_session(model)
    out = rembg.remove(rgb, session=session)
    return np.asarray(out.convert("RGBA"))[..., 3]


def prepare_image(
    source: ImageSource,
    *,
    size: int = 224,
    foreground_ratio: float | None = DEFAULT_FOREGROUND_RATIO,
    background: Literal["auto", "remove", "keep"] = "auto",
    name: str | None = None,
    max_pixels: int = MAX_PIXELS,
    first_frame: bool = False,
) -> tuple[Image.Image, ImageInfo]:
    """Decode, orient, convert and frame an input like the training renders.

    Args:
        source: see `open_image`.
        size: output side in pixels (the model's `data.img_size`).
        foreground_ratio: the object's longest side over the image side after framing, in (0, 1]; None keeps
            the input's framing (only padded to a square).
        background: "auto": find the object from the alpha channel, else from a plain border colour (the
            white-background heuristic; a plain non-white background is also replaced by white), else use the
            whole image; "remove": use `remove_background` (rembg) when there is no alpha channel;
            "keep": no object detection, just pad to a square.
        name, max_pixels, first_frame: see `open_image`.

    Returns:
        (RGB PIL image of size x size, ImageInfo).
    """
    if foreground_ratio is not None and not 0.05 <= foreground_ratio <= 1.0:
        raise AonetError(f"foreground_ratio must be in [0.05, 1], got {foreground_ratio}")
    if background not in ("auto", "remove", "keep"):
        raise AonetError(f"background must be auto, remove or keep, got {background!r}")
    rgba_image, info, has_alpha = open_image(
        source, name=name, max_pixels=max_pixels, first_frame=first_frame
    )
    rgba = np.asarray(rgba_image)
    if background != "keep" and not has_alpha and background == "remove":
        rgba = np.concatenate(
            [rgba[..., :3], remove_background(rgba_image.convert("RGB"))[..., None]], axis=2
        )
        has_alpha, info.background = True, "removed"
    rgb = composite_on_white(rgba) if has_alpha else np.ascontiguousarray(rgba[..., :3])
    box = None
    if background != "keep":
        if has_alpha:
            info.background = info.background if info.background == "removed" else "alpha"
            box = mask_box(rgba[..., 3] > 127)
        else:
            mask, colour = plain_background_mask(rgb)
            if mask is not None:
                info.background = "plain"
                box = mask_box(mask)
                if int(colour.min()) < 235:  # plain but not white: whiten it, as in the renders
                    rgb = np.where(mask[..., None], rgb, np.uint8(WHITE))
                    info.notes.append(
                        f"replaced plain background colour {tuple(int(c) for c in colour)} by white"
                    )
            else:
                info.notes.append("no plain background found: using the whole image (try background removal)")
        if box is None and info.background != "none":
            info.notes.append("no object found against the background: using the whole image")
    info.box = box
    return frame_object(rgb, box, size, foreground_ratio), info


def load_image(source: ImageSource, *, size: int = 224, **kwargs: Any) -> Any:
    """`prepare_image` as a tensor: (3, size, size) float32 in [0, 1], RGB, object framed like training.

    Keyword arguments are those of `prepare_image`. Raises AonetError naming the input for bad inputs.
    """
    image, _ = prepare_image(source, size=size, **kwargs)
    return to_tensor(image)


def to_tensor(image: Image.Image) -> Any:
    """RGB PIL image -> (3, H, W) float32 tensor in [0, 1]."""
    import torch

    return (
        torch.from_numpy(np.asarray(image.convert("RGB"), dtype=np.float32) / 255.0)
        .permute(2, 0, 1)
        .contiguous()
    )
