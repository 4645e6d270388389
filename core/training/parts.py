"""The part prior (issue 14, section 4): a stage-1 training term that ties regions to body
parts, the prior whose absence the supplement (D) names as ANGIE's failure mode.

Region k < len(PARTS) is pulled towards the centroid of part k's 2D joints (synthetic
footage carries them in joints.npy; see data.ClipDataset.joints) by an L1 on its mean,
in the regions' grid units ([-1, 1]).  Two optional terms: `part_heatmap_loss` pulls its
heatmap towards Gaussians along the part's bone (the L1 alone let a hand's region spread
over the forearm and torso, its mean travelling a third of the hand's way), and
`part_mask_loss` gives the flow's masks the pixels near a bone to that part's region
(docs/MODEL_HISTORY.md, "What limits the arms' travel").  Regions beyond the parts stay unsupervised.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from ..errors import AngieInputError

#: (part, the joints whose centroid is the part's centre); the names are synth's POINTS
PARTS = (
    ("head", ("head_top", "nose")),
    ("neck", ("neck",)),
    ("torso", ("neck", "r_hip", "l_hip")),
    ("hips", ("r_hip", "l_hip")),
    ("r_upper_arm", ("r_shoulder", "r_elbow")),
    ("r_forearm", ("r_elbow", "r_wrist")),
    ("r_hand", ("r_wrist", "r_hand_tip")),
    ("l_upper_arm", ("l_shoulder", "l_elbow")),
    ("l_forearm", ("l_elbow", "l_wrist")),
    ("l_hand", ("l_wrist", "l_hand_tip")),
)


def region_parts(num_regions: int) -> list[str]:
    """The part each region is tied to ('' for the free ones), region order."""
    return [PARTS[k][0] if k < len(PARTS) else "" for k in range(num_regions)]


def part_matrix(joint_names, num_regions: int) -> np.ndarray:
    """(P, J) float32 averaging matrix: joints (J, 2) -> part centres (P, 2), P =
    min(num_regions, len(PARTS)).  A footage whose joints lack a part's names is refused."""
    names = list(joint_names or [])
    index = {n: i for i, n in enumerate(names)}
    P = min(num_regions, len(PARTS))
    m = np.zeros((P, len(names)), np.float32)
    for p, (part, joints) in enumerate(PARTS[:P]):
        missing = [j for j in joints if j not in index]
        if missing:
            raise AngieInputError(f"the part prior needs the joint(s) {', '.join(missing)} for part "
                                  f"'{part}', which the footage's joints ({', '.join(names) or 'none'}) "
                                  "lack; train without --part-prior")
        for j in joints:
            m[p, index[j]] = 1.0 / len(joints)
    return m


def part_targets(joints: np.ndarray, matrix: np.ndarray, device=None) -> torch.Tensor:
    """Joints (B, J, 2) as fractions of the side (x right, y down) -> part centres
    (B, P, 2) in grid units (-1 left/top, +1 right/bottom), the units of region means."""
    centres = np.einsum("pj,bjc->bpc", matrix, np.asarray(joints, np.float32))
    return torch.from_numpy(2.0 * centres - 1.0).to(device)


def part_prior_loss(mu: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Mean L1 between the first P region means (B, R, 2) and the part centres (B, P, 2)."""
    P = targets.shape[1]
    return (mu[:, :P].float() - targets).abs().mean()


#: std (grid units) of the Gaussians a part's heatmap is pulled to: 0.06 = 3 % of the
#: side, two heatmap pixels at 64 x 64, about half a hand's length at 128 px
PART_SIGMA = 0.06
#: points along a bone whose Gaussians make a two-joint part's target
SEGMENT_POINTS = 9


def segment_matrix(joint_names, num_regions: int) -> np.ndarray:
    """(P, 2, J) float32: joints (J, 2) -> the two ends of each part's bone.  A part of
    two joints (an arm's segment, a hand, the head, the hips) is the bone between them,
    so the heatmap it is pulled to is elongated along it and the region's affine (from
    its covariance) turns with the limb; a part of one or three joints (neck, torso) is
    its centroid at both ends (an isotropic target, centred where the L1 pulls)."""
    centre = part_matrix(joint_names, num_regions)
    index = {n: i for i, n in enumerate(joint_names)}
    m = np.repeat(centre[:, None], 2, axis=1)
    for p, (_, joints) in enumerate(PARTS[:len(centre)]):
        if len(joints) == 2:
            m[p] = 0.0
            m[p, 0, index[joints[0]]] = m[p, 1, index[joints[1]]] = 1.0
    return m


def part_points(joints: np.ndarray, segments: np.ndarray, device=None,
                n: int = SEGMENT_POINTS) -> torch.Tensor:
    """Joints (B, J, 2) as fractions of the side -> (B, P, n, 2) points evenly along each
    part's bone (segment_matrix), in grid units; their mean is the part's centre."""
    ends = np.einsum("pej,bjc->bpec", segments, np.asarray(joints, np.float32))
    t = np.linspace(0.0, 1.0, n, dtype=np.float32)[None, None, :, None]
    pts = ends[:, :, :1] + t * (ends[:, :, 1:] - ends[:, :, :1])
    return torch.from_numpy(2.0 * pts - 1.0).to(device)


def part_heatmap_loss(log_heatmap: torch.Tensor, points: torch.Tensor,
                      sigma: float = PART_SIGMA) -> torch.Tensor:
    """Mean KL divergence (nats) from each part's target to the first P region heatmaps,
    given as their logs (B, R, h, w): 0 when region k's heatmap is the target.  The
    target of part k is the mixture of Gaussians of std `sigma` at its points (B, P, n, 2)
    (`part_points`; (B, P, 2): one point, a single Gaussian).  A gradient reaches every
    pixel's logit, also where the heatmap has no mass yet (the L1 on the mean moves only
    what is there)."""
    from ..regions import make_grid
    if points.dim() == 3:
        points = points[:, :, None]
    b, _, h, w = log_heatmap.shape
    P = points.shape[1]
    grid = make_grid(h, w, log_heatmap.device, torch.float32).view(1, 1, 1, h * w, 2)
    d2 = ((grid - points.float()[:, :, :, None, :]) ** 2).sum(-1)           # (B, P, n, h*w)
    log_t = F.log_softmax(torch.logsumexp(-d2 / (2.0 * sigma ** 2), dim=2), dim=-1)
    logq = log_heatmap[:, :P].float().reshape(b, P, h * w)
    return (log_t.exp() * (log_t - logq)).sum(-1).mean()


def segment_d2(a: torch.Tensor, e: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """Squared distance (grid units) of every pixel centre of an h x w map to each of the
    segments from a to e (B, S, 2): (B, S, h*w)."""
    from ..regions import make_grid
    grid = make_grid(h, w, a.device, torch.float32).view(1, 1, h * w, 2)
    a, e = a.float()[:, :, None], e.float()[:, :, None]                 # (B, S, 1, 2)
    ab = e - a
    t = (((grid - a) * ab).sum(-1, keepdim=True)
         / (ab * ab).sum(-1, keepdim=True).clamp_min(1e-12)).clamp(0.0, 1.0)
    return ((grid - (a + t * ab)) ** 2).sum(-1)


#: pixels within this distance (grid units; 3 % of the side) of a part's bone are that
#: part's for the mask term; the rest of the frame is left to the losses
MASK_RADIUS = 0.06


def part_mask_loss(mask_logits: torch.Tensor, points: torch.Tensor,
                   radius: float = MASK_RADIUS) -> torch.Tensor:
    """Cross-entropy of the flow predictor's masks (B, K + 1, h, w; channel 0 the
    background, k + 1 region k) on the pixels of the driving frame that lie within
    `radius` of a part's bone (from its first to its last point (B, P, n, 2),
    `part_points`; a one-point part is a disk): such a pixel should
    move with its nearest part's region.  Without it the masks of a briefly trained
    stage 1 gave every pixel to the torso and background regions, so the hands' regions
    moved and the frames did not (docs/MODEL_HISTORY.md, "What limits the arms' travel").  0 when no
    pixel is near a bone."""
    b, _, h, w = mask_logits.shape
    d = segment_d2(points[:, :, 0], points[:, :, -1], h, w)        # (B, P, h*w) to the bone
    dmin, part = d.min(dim=1)
    label = torch.where(dmin <= radius ** 2, part + 1, torch.full_like(part, -100)).view(b, h, w)
    if not bool((label >= 0).any()):
        return mask_logits.float().sum() * 0.0
    return F.cross_entropy(mask_logits.float(), label, ignore_index=-100)


# ------------------------------------------------------------------ the hand term

#: the hands' bones, wrist to hand tip, whose pixels the hand term weighs
HAND_BONES = (("r_wrist", "r_hand_tip"), ("l_wrist", "l_hand_tip"))
#: pixels within this distance (grid units; 5 % of the side, about a hand's length at
#: 128 px) of a hand's bone, in the source or the driving frame, are the hand term's
HAND_RADIUS = 0.1


def hand_matrix(joint_names) -> np.ndarray:
    """(H, 2, J) float32: joints (J, 2) -> the two ends of each hand's bone.  Footage
    whose joints lack a hand's names is refused."""
    names = list(joint_names or [])
    index = {n: i for i, n in enumerate(names)}
    missing = [j for bone in HAND_BONES for j in bone if j not in index]
    if missing:
        raise AngieInputError(f"the hand term needs the joint(s) {', '.join(missing)}, which the "
                              f"footage's joints ({', '.join(names) or 'none'}) lack; train "
                              "without --hand-l1")
    m = np.zeros((len(HAND_BONES), 2, len(names)), np.float32)
    for h, (a, b) in enumerate(HAND_BONES):
        m[h, 0, index[a]] = m[h, 1, index[b]] = 1.0
    return m


def hand_bones(joints: np.ndarray, matrix: np.ndarray, device=None) -> torch.Tensor:
    """Joints (B, J, 2) as fractions of the side -> the hands' bones (B, H, 2, 2) in grid units."""
    ends = np.einsum("hej,bjc->bhec", matrix, np.asarray(joints, np.float32))
    return torch.from_numpy(2.0 * ends - 1.0).to(device)


def near_bones(bones: torch.Tensor, h: int, w: int, radius: float = HAND_RADIUS) -> torch.Tensor:
    """(B, 1, h, w) float: 1 at the pixels within `radius` of one of the bones (B, H, 2, 2)."""
    d2 = segment_d2(bones[:, :, 0], bones[:, :, 1], h, w).min(dim=1).values    # (B, h*w)
    return (d2 <= radius ** 2).float().view(-1, 1, h, w)


def hand_l1(pred: torch.Tensor, driving: torch.Tensor, source_bones: torch.Tensor,
            driving_bones: torch.Tensor, radius: float = HAND_RADIUS) -> torch.Tensor:
    """Mean |pred - driving| over the pixels near a hand in the driving frame (where the
    hand is to be drawn) or in the source (where it was, and a warp leaves its ghost):
    the whole-frame losses weigh a hand's few pixels as little as any others, and the
    shipped model drew moving hands faint and doubled.  0 when no pixel is near a hand."""
    h, w = driving.shape[2:]
    mask = torch.maximum(near_bones(source_bones, h, w, radius), near_bones(driving_bones, h, w, radius))
    err = (pred.float() - driving.float()).abs().mean(1, keepdim=True)
    return (err * mask).sum() / mask.sum().clamp_min(1.0)
