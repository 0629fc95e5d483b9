"""Turning what a caller has (a file path, encoded bytes, a PIL image, a numpy array) into
the PNG or JPEG bytes the server decodes."""

from __future__ import annotations

import io
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Optional, Union

if TYPE_CHECKING:
    import numpy as np
    import numpy.typing as npt
    from PIL import Image as PILImage

ImageLike = Union[str, "os.PathLike[str]", bytes, bytearray, memoryview, "PILImage.Image", "npt.NDArray[Any]"]

_PNG = b"\x89PNG\r\n\x1a\n"
_JPEG = b"\xff\xd8\xff"


@dataclass
class EncodedImage:
    """Image bytes ready to send. ``scale`` is new size / original size (boxes given in the
    original pixels are multiplied by it when ``max_side`` shrank the image)."""

    data: bytes
    media_type: str
    scale: float = 1.0

    @property
    def format(self) -> str:
        return "png" if self.media_type == "image/png" else "jpeg"


def sniff(data: bytes) -> Optional[str]:
    """``image/png`` / ``image/jpeg`` from the magic bytes, else None."""
    if data.startswith(_PNG):
        return "image/png"
    if data.startswith(_JPEG):
        return "image/jpeg"
    return None


def _normalise_format(fmt: Optional[str]) -> Optional[str]:
    if fmt is None:
        return None
    f = fmt.lower()
    if f in ("jpg", "jpeg", "image/jpeg"):
        return "jpeg"
    if f in ("png", "image/png"):
        return "png"
    raise ValueError(f"image format must be 'png' or 'jpeg', got {fmt!r}")


def _to_pil(image: Any) -> PILImage.Image:
    from PIL import Image

    if isinstance(image, Image.Image):
        return image
    import numpy as np

    if isinstance(image, np.ndarray):
        a = image
        if a.dtype != np.uint8:
            if np.issubdtype(a.dtype, np.floating) and a.size and float(a.max()) <= 1.0:
                a = (np.clip(a, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
            else:
                a = np.clip(a, 0, 255).astype(np.uint8)
        if a.ndim == 3 and a.shape[2] == 1:
            a = a[:, :, 0]
        if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] not in (3, 4)):
            raise ValueError(f"an image array is HxW, HxWx3 (RGB) or HxWx4 (RGBA), got shape {a.shape}")
        return Image.fromarray(np.ascontiguousarray(a))
    raise TypeError(f"not an image: {type(image).__name__}")


def _encode_pil(im: PILImage.Image, fmt: str, quality: int) -> bytes:
    if fmt == "jpeg":
        if im.mode not in ("RGB", "L"):
            im = im.convert("RGB")
    elif im.mode not in ("RGB", "RGBA", "L", "LA", "P", "I;16"):
        im = im.convert("RGB")
    buf = io.BytesIO()
    if fmt == "jpeg":
        im.save(buf, format="JPEG", quality=quality)
    else:
        im.save(buf, format="PNG")
    return buf.getvalue()


def _resize(im: PILImage.Image, max_side: Optional[int]) -> tuple[PILImage.Image, float]:
    if not max_side:
        return im, 1.0
    w, h = im.size
    longest = max(w, h)
    if longest <= max_side:
        return im, 1.0
    s = max_side / longest
    from PIL import Image

    size = (max(1, round(w * s)), max(1, round(h * s)))
    resized = im.resize(size, Image.Resampling.BILINEAR if hasattr(Image, "Resampling") else 2)
    return resized, size[0] / w


def encode_image(
    image: ImageLike,
    *,
    format: Optional[str] = None,
    quality: int = 90,
    max_side: Optional[int] = None,
) -> EncodedImage:
    """PNG or JPEG bytes for ``image``.

    Encoded bytes and files (PNG or JPEG) are sent unchanged unless ``format`` asks for the
    other encoding or ``max_side`` shrinks them; other files (BMP, WebP, ...), PIL images and
    numpy arrays (HxWx3 RGB, HxWx4 RGBA, HxW grey; uint8, or floats in [0, 1]) are encoded
    as ``format`` (default PNG, lossless). ``max_side`` downscales so the longest side is at
    most that many pixels.
    """
    fmt = _normalise_format(format)
    raw: Optional[bytes] = None
    if isinstance(image, (str, os.PathLike)):
        raw = Path(image).read_bytes()
    elif isinstance(image, (bytes, bytearray, memoryview)):
        raw = bytes(image)
    if raw is not None:
        kind = sniff(raw)
        if kind is not None and not max_side and (fmt is None or kind == f"image/{fmt}"):
            return EncodedImage(raw, kind)
        from PIL import Image

        try:
            im: PILImage.Image = Image.open(io.BytesIO(raw))
            im.load()
        except Exception as e:
            raise ValueError(f"cannot decode image ({len(raw)} bytes): {e}") from e
        if not max_side and fmt is None and kind is None:
            fmt = "png"
        elif fmt is None:
            fmt = "jpeg" if kind == "image/jpeg" else "png"
    else:
        im = _to_pil(image)
        fmt = fmt or "png"
    im, scale = _resize(im, max_side)
    return EncodedImage(_encode_pil(im, fmt, quality), f"image/{fmt}", scale)


def image_size(data: bytes) -> tuple[int, int]:
    """(width, height) of encoded image bytes."""
    from PIL import Image

    with Image.open(io.BytesIO(data)) as im:
        return int(im.size[0]), int(im.size[1])


def decode_rgb(data: bytes) -> np.ndarray[Any, Any]:
    """HxWx3 uint8 RGB pixels of encoded image bytes."""
    import numpy as np
    from PIL import Image

    with Image.open(io.BytesIO(data)) as im:
        return np.asarray(im.convert("RGB"))
