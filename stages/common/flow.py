"""Dense optical flow between two frames (OpenCV's DIS, medium preset) and backward warping
by a flow field; shared by temporal smoothing and the warping-error metric.

``flow(src_gray, dst_gray)`` is f32[H,W,2] px such that dst(x + flow(x)) ~ src(x); images u8
or f32 [H,W]. ``warp(img, fl)`` samples img at x + fl(x) (bilinear, border replicated).
"""

from __future__ import annotations

import numpy as np


def flow(src_gray: np.ndarray, dst_gray: np.ndarray, dis=None) -> np.ndarray:
    """f32[H,W,2] DIS optical flow from src to dst: pixel x of src is at x + flow(x) in dst."""
    import cv2

    dis = dis or cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    return dis.calc(src_gray, dst_gray, None)


def warp(img: np.ndarray, fl: np.ndarray) -> np.ndarray:
    """img sampled at x + fl(x) (bilinear, border replicated): `img` of frame k seen in frame t
    when fl is the flow from t to k."""
    import cv2

    H, W = fl.shape[:2]
    xs, ys = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    return cv2.remap(img, xs + fl[..., 0], ys + fl[..., 1], cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)
