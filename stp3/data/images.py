"""Camera images: decode (files and cached JPEGs), resize + crop to ``image.final_dim``, encode, normalise.

No HDF5 and no dataset here: the network (normalise), preprocessing (decode, resize-crop, encode) and the dataset
(decode cached JPEGs) share these. Images are RGB uint8, (H, W, 3) channel-last on the CPU side and (..., 3, H, W)
channel-first in batches; the resize + crop is geometry.resize_crop_params.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import torch

from stp3.errors import UserError
from stp3.geometry import resize_crop_params


def image_transform(orig_hw: Sequence[int], image_cfg) -> tuple[float, int, int]:
    """(scale, crop_top, crop_left) for an original (H, W) image under the config's resize and crop."""
    return resize_crop_params(orig_hw, image_cfg.final_dim, image_cfg.resize_scale, image_cfg.top_crop)


def resize_crop(img: np.ndarray, image_cfg) -> np.ndarray:
    """Original (H, W, 3) uint8 -> (h, w, 3) uint8 at ``image.final_dim``: resize (area filter), then crop
    ``crop_top`` rows and centre horizontally (geometry.resize_crop_params)."""
    H, W = img.shape[:2]
    scale, top, left = image_transform((H, W), image_cfg)
    h, w = image_cfg.final_dim
    new = (int(round(W * scale)), int(round(H * scale)))
    small = cv2.resize(img, new, interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
    return np.ascontiguousarray(small[top : top + h, left : left + w])


def read_image(path: str | Path) -> np.ndarray:
    """Decode an image file -> (H, W, 3) uint8 RGB; UserError naming the file when missing or corrupt."""
    path = Path(path)
    data = np.fromfile(path, dtype=np.uint8) if path.is_file() else None
    img = cv2.imdecode(data, cv2.IMREAD_COLOR) if data is not None and data.size else None
    if img is None:
        raise UserError(
            f"image {path} is missing or cannot be decoded; restore the file or skip it "
            f"(stp3 preprocess records such samples as skipped)"
        )
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def encode_jpeg(img: np.ndarray, quality: int = 95) -> bytes:
    """(H, W, 3) uint8 RGB -> JPEG bytes."""
    ok, buf = cv2.imencode(
        ".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)]
    )
    assert ok
    return buf.tobytes()


def decode_jpeg_into(buf: np.ndarray, out: np.ndarray) -> None:
    """Decode an encoded JPEG (1-D uint8) straight into ``out`` (3, H, W) uint8 as RGB planes (channel-first),
    without an intermediate RGB image: cv2.split writes the B, G, R planes into out[2], out[1], out[0]."""
    img = cv2.imdecode(np.asarray(buf, dtype=np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise UserError("a cached JPEG cannot be decoded; run `stp3 preprocess --check` on the cache")
    if img.shape[:2] != out.shape[1:]:
        raise UserError(
            f"a cached JPEG is {img.shape[1]}x{img.shape[0]}, expected {out.shape[2]}x{out.shape[1]} "
            "(image.final_dim); rerun stp3 preprocess --cache-images with this config"
        )
    cv2.split(img, [out[2], out[1], out[0]])


def normalize_images(image: torch.Tensor, mean: Sequence[float], std: Sequence[float]) -> torch.Tensor:
    """The batch's uint8 images -> float32 (x / 255 - mean) / std, on image's device (call it there, e.g. as the
    network's first operation, so that the loader moves 4x fewer bytes).

    image: (..., 3, H, W) uint8 RGB (the batch key ``image``: (B, R, N, 3, H, W)); mean, std: 3 floats in [0, 1]
    units. Returns (..., 3, H, W) float32. Raises UserError for any other dtype (float input is most likely
    already normalized: normalizing twice would silently shift every pixel)."""
    if not isinstance(image, torch.Tensor) or image.dtype != torch.uint8:
        got = image.dtype if isinstance(image, torch.Tensor) else type(image).__name__
        raise UserError(
            f"normalize_images needs the batch's uint8 'image' tensor (..., 3, H, W), got {got}: "
            "images are normalized once, by the network (stp3/data/images.py)"
        )
    if image.ndim < 3 or image.shape[-3] != 3:
        raise UserError(f"normalize_images needs images (..., 3, H, W), got shape {tuple(image.shape)}")
    mean_t = torch.as_tensor(mean, dtype=torch.float32, device=image.device).view(3, 1, 1)
    std_t = torch.as_tensor(std, dtype=torch.float32, device=image.device).view(3, 1, 1)
    # one multiply-add per pixel: x * (1 / (255 std)) + (-mean / std)
    return torch.addcmul(-mean_t / std_t, image.to(torch.float32), 1.0 / (255.0 * std_t))
