"""Corners tracked through a video (`CornerTracker`: pyramidal Lucas-Kanade, OpenCV).

    tracker = CornerTracker()
    for gray in frames:                      # (H, W) uint8
        points, ids = tracker.track(gray)    # (N, 2) float32 px, (N,) int64 track ids
"""

from __future__ import annotations

import cv2
import numpy as np


class CornerTracker:
    """Corners tracked through a video (pyramidal Lucas-Kanade, OpenCV).

    Each call takes the next frame and returns the corners in it with their track ids:
    the previous frame's corners followed forward, kept where tracking them back lands
    within `fb_max_px` of where they started, and new corners (Shi-Tomasi) at least
    `min_distance_px` from every kept one, up to `max_corners`.
    """

    def __init__(self, max_corners: int = 1500, min_distance_px: int = 8,
                 quality: float = 0.003, fb_max_px: float = 2.0) -> None:
        if max_corners < 1 or min_distance_px < 1 or not quality > 0 or not fb_max_px > 0:
            raise ValueError("CornerTracker: max_corners, min_distance_px, quality and "
                             "fb_max_px must be positive")
        self.max_corners = int(max_corners)
        self.min_distance_px = int(min_distance_px)
        self.quality = float(quality)
        self.fb_max_px = float(fb_max_px)
        self._gray: np.ndarray | None = None
        self._points = np.zeros((0, 2), np.float32)
        self._ids = np.zeros(0, np.int64)
        self._next_id = 0
        self._lk = dict(winSize=(31, 31), maxLevel=4,
                        criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))

    def track(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Args: gray: (H, W) uint8. Returns (N, 2) float32 pixel positions (OpenCV
        convention: the first pixel's centre at 0) and (N,) int64 track ids."""
        if gray.ndim != 2 or gray.dtype != np.uint8:
            raise ValueError(f"CornerTracker.track: expected (H, W) uint8, got "
                             f"{gray.shape} {gray.dtype}")
        h, w = gray.shape
        points, ids = self._points, self._ids
        if self._gray is not None and self._gray.shape != gray.shape:
            points, ids = points[:0], ids[:0]
        if len(points):
            p0 = points.reshape(-1, 1, 2)
            p1, st, _ = cv2.calcOpticalFlowPyrLK(self._gray, gray, p0, None, **self._lk)
            back, st_b, _ = cv2.calcOpticalFlowPyrLK(gray, self._gray, p1, None, **self._lk)
            p1, back = p1.reshape(-1, 2), back.reshape(-1, 2)
            ok = (st.ravel() == 1) & (st_b.ravel() == 1) \
                & (np.linalg.norm(back - points, axis=1) < self.fb_max_px) \
                & (p1[:, 0] >= 0) & (p1[:, 1] >= 0) & (p1[:, 0] <= w - 1) & (p1[:, 1] <= h - 1)
            points, ids = p1[ok], ids[ok]
        room = self.max_corners - len(points)
        if room > self.max_corners // 10:
            # Blocked: a square of the minimum distance around every kept corner.
            r = self.min_distance_px
            blocked = np.zeros((h, w), np.uint8)
            xy = np.round(points).astype(np.int64)
            blocked[xy[:, 1], xy[:, 0]] = 1
            blocked = cv2.dilate(blocked, np.ones((2 * r + 1, 2 * r + 1), np.uint8))
            mask = np.where(blocked > 0, 0, 255).astype(np.uint8)
            new = cv2.goodFeaturesToTrack(gray, room, self.quality, self.min_distance_px,
                                          mask=mask, blockSize=5)
            if new is not None:
                new = new.reshape(-1, 2).astype(np.float32)
                points = np.concatenate([points, new])
                ids = np.concatenate([ids, np.arange(self._next_id,
                                                     self._next_id + len(new))])
                self._next_id += len(new)
        self._gray, self._points, self._ids = gray, points, ids
        return points.copy(), ids.copy()


__all__ = ["CornerTracker"]
