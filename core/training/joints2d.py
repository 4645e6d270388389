"""2D joints of real footage with MediaPipe Pose, for `python -m core prepare --pose`.

MediaPipe is optional (pyproject group `pose`, `make env` builds .venv-pose) and is only
imported by `require()`, which `prepare --pose` calls before any work: the runtime the
extension ships never imports it.

The 13 joints are synth_draw.POINTS, "r_" the person's right (the image's left for a
person facing the camera, as MediaPipe's own "right"), in fractions of the prepared
square's side, x right and y down (MediaPipe's normalised landmarks of that square):

- nose, shoulders, elbows, wrists, hips: MediaPipe's landmarks of those names;
- neck: the middle of the shoulders;
- hand tips: the middle of the index and pinky landmarks (MediaPipe puts them on the
  knuckles, so this is the end of the palm, short of the synthetic speaker's finger tips;
  the mean of two is steadier than either when one is hidden);
- head top: the top of the skull, estimated from the face, see head_top().

Visibility is MediaPipe's per landmark (the smaller of the landmarks a derived joint
uses); frames where no person is found carry the joints of the previous frame with one
(of the next, at the start) and visibility 0.
"""
from __future__ import annotations

import sys
import time

import numpy as np

from ..errors import AngieInputError

MEDIAPIPE_VERSION = "0.10.21"
SOURCE = f"mediapipe {MEDIAPIPE_VERSION} pose, model_complexity 1"
FIX = f"`make env` builds .venv-pose with it, or `pip install mediapipe=={MEDIAPIPE_VERSION}`"

# MediaPipe Pose landmark indices (BlazePose topology; left/right are the person's)
_NOSE, _L_EYE, _R_EYE, _L_EAR, _R_EAR, _MOUTH_L, _MOUTH_R = 0, 2, 5, 7, 8, 9, 10
_L_SH, _R_SH, _L_EL, _R_EL, _L_WR, _R_WR = 11, 12, 13, 14, 15, 16
_L_PINKY, _R_PINKY, _L_INDEX, _R_INDEX, _L_HIP, _R_HIP = 17, 18, 19, 20, 23, 24

#: the names of core/lab/synth_draw.py's POINTS (the lab is not shipped, so they are
#: repeated here; tests/pose checks that they agree)
POINTS = ("head_top", "nose", "neck", "r_shoulder", "l_shoulder", "r_elbow", "l_elbow",
          "r_wrist", "l_wrist", "r_hand_tip", "l_hand_tip", "r_hip", "l_hip")

#: head top above the eyes' middle, in eye-to-mouth distances and in ear-to-ear distances
#: (adult head: eye line to vertex about 11.5 cm, eyes to mouth about 6.5 cm, ear to ear
#: about 14 cm); the larger estimate wins, since turning the head shortens the ears'
#: distance in the picture and nodding shortens the eye-to-mouth one
HEAD_TOP_PER_EYE_MOUTH = 1.75
HEAD_TOP_PER_EARS = 0.80


def require():
    """MediaPipe's pose solution module, or a one-line AngieInputError naming the fix."""
    try:
        import mediapipe
        from mediapipe.python.solutions import pose as mp_pose
    except ImportError as e:
        raise AngieInputError(f"--pose needs MediaPipe {MEDIAPIPE_VERSION}, which {sys.executable} "
                              f"cannot import ({e}); {FIX}") from None
    got = getattr(mediapipe, "__version__", "?")
    if got != MEDIAPIPE_VERSION:
        # later wheels ship no pose model and would fetch one at run time
        raise AngieInputError(f"--pose needs MediaPipe {MEDIAPIPE_VERSION}, not {got} ({sys.executable}); "
                              f"{FIX}")
    return mp_pose


def head_top(lm: np.ndarray) -> tuple[np.ndarray, float]:
    """The top of the skull from landmarks (33, 4) (x, y in the same units, z, visibility):
    up the face's axis (from the mouth's middle through the eyes' middle) from the eyes'
    middle, by the larger of the two head-size estimates above; -> (xy, visibility)."""
    eyes = 0.5 * (lm[_L_EYE, :2] + lm[_R_EYE, :2])
    mouth = 0.5 * (lm[_MOUTH_L, :2] + lm[_MOUTH_R, :2])
    up = eyes - mouth
    em = float(np.hypot(*up))
    ears = float(np.hypot(*(lm[_L_EAR, :2] - lm[_R_EAR, :2])))
    if em < 1e-9:                                   # a degenerate face: straight up
        up, em = np.array([0.0, -1.0]), 0.0
    else:
        up = up / em
    length = max(HEAD_TOP_PER_EYE_MOUTH * em, HEAD_TOP_PER_EARS * ears)
    vis = float(min(lm[_L_EYE, 3], lm[_R_EYE, 3], lm[_MOUTH_L, 3], lm[_MOUTH_R, 3]))
    return eyes + up * length, vis


def to_points(lm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """MediaPipe's 33 landmarks (33, 4) -> the 13 POINTS (13, 2) and their visibility (13,)."""
    def mid(a, b):
        return 0.5 * (lm[a, :2] + lm[b, :2]), float(min(lm[a, 3], lm[b, 3]))

    def one(a):
        return lm[a, :2], float(lm[a, 3])
    top = head_top(lm)
    pts = [top, one(_NOSE), mid(_L_SH, _R_SH), one(_R_SH), one(_L_SH), one(_R_EL), one(_L_EL),
           one(_R_WR), one(_L_WR), mid(_R_INDEX, _R_PINKY), mid(_L_INDEX, _L_PINKY),
           one(_R_HIP), one(_L_HIP)]
    return (np.array([p for p, _ in pts], np.float64),
            np.array([v for _, v in pts], np.float64))


class PoseTracker:
    """MediaPipe Pose over one video's square frames in order (its tracking mode: the
    landmarks of one frame seed the next); `add` each shown source frame, then `result`.

    The frames are the prepared squares at the source's size, not the model's: MediaPipe
    warps its own 224-pixel detector input and 256-pixel landmark crop out of the picture
    it gets, so a person smaller than the frame keeps the source's detail, at no cost
    (measured: 21 ms a frame on a 2160-pixel square, 20 ms on a 256-pixel one), while the
    model's 64 or 256 pixels would be blown up into that crop."""

    def __init__(self):
        mp_pose = require()
        self._pose = mp_pose.Pose(static_image_mode=False, model_complexity=1,
                                  smooth_landmarks=True, enable_segmentation=False)
        self._pts: list = []            # per source frame: (13, 2) or None
        self._vis: list = []
        self._rep: list[int] = []
        self.seconds = 0.0

    def add(self, square: np.ndarray, repeat: int) -> None:
        """One uint8 RGB square (side, side, 3), shown for `repeat` output frames."""
        if repeat <= 0:
            return
        t0 = time.perf_counter()
        res = self._pose.process(np.ascontiguousarray(square))
        self.seconds += time.perf_counter() - t0
        if res.pose_landmarks is None:
            self._pts.append(None)
            self._vis.append(None)
        else:
            lm = np.array([(p.x, p.y, p.z, p.visibility) for p in res.pose_landmarks.landmark],
                          np.float64)
            pts, vis = to_points(lm)
            self._pts.append(pts)
            self._vis.append(vis)
        self._rep.append(int(repeat))

    @property
    def frames_seen(self) -> int:
        return len(self._rep)

    @property
    def frames_found(self) -> int:
        return sum(p is not None for p in self._pts)

    def result(self, n: int):
        """(joints (n, 13, 2) float32, visibility (n, 13) float32) for the first n output
        frames, or None when no frame has a person."""
        found = [i for i, p in enumerate(self._pts) if p is not None]
        if not found:
            return None
        pts, vis = list(self._pts), list(self._vis)
        last = found[0]                 # before the first person: the first one's joints
        for i in range(len(pts)):
            if pts[i] is None:
                pts[i], vis[i] = pts[last], np.zeros(len(pts[last]))
            else:
                last = i
        rep = np.asarray(self._rep, np.int64)
        j = np.repeat(np.stack(pts), rep, axis=0)[:n]
        v = np.repeat(np.stack(vis), rep, axis=0)[:n]
        if len(j) < n:
            raise ValueError(f"pose of {len(j)} frames for {n} prepared ones")
        return j.astype(np.float32), np.clip(v, 0.0, 1.0).astype(np.float32)

    def close(self) -> None:
        self._pose.close()
