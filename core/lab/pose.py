"""The pose extractor of the frame-space metrics: 2D joints from frames (the lab's OpenPose).

A small CNN, trained on synthetic frames and their `joints_2d` (`train --stage pose`),
that reads the joints the evaluation measures on generated and real frames.
Details: docs/ARCHITECTURE.md, "core/lab/pose.py".

    python -m core.lab.pose --pose RUN/pose.safetensors --data DATA [--split test|all]

prints its mean joint error on a prepared dataset with joints.
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from ..errors import AngieInputError

PREFIX = "pose."
STAGE = "pose"
#: the network's input side (frames of any size are resized to it) and the replicated
#: margin around it: heatmaps cover [-PAD / SIZE, 1 + PAD / SIZE] of the frame, so joints a
#: little outside it (hips of a close framing) can still be read
SIZE = 64
PAD = 8
WIDTH = 16
STRIDE = 4                        # heatmap cell = STRIDE input pixels
DEFAULT_STEPS = 600
DEFAULT_BATCH = 32
DEFAULT_LR = 2e-3


def _cbr(cin, cout, stride=1, dilation=1):
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, dilation, dilation=dilation, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class PoseNet(nn.Module):
    """Frames (B, 3, H, W) in [0, 1] -> joints (B, J, 2), x right and y down as fractions
    of the frame's side.  Heatmaps at 1/4 of the padded input and a soft-argmax (integral
    regression): sub-cell coordinates, translation-equivariant (framing jitter and
    unseen looks move the body, not the mapping), trained end to end on coordinates."""

    def __init__(self, names, size: int = SIZE, pad: int = PAD, width: int = WIDTH):
        super().__init__()
        self.names = [str(n) for n in names]
        self.size, self.pad, self.width = int(size), int(pad), int(width)
        P = self.size + 2 * self.pad
        if P % (2 * STRIDE) or self.size < 16:
            raise AngieInputError(f"pose net: size + 2 pad ({P}) must be a multiple of {2 * STRIDE}")
        w, J = self.width, len(self.names)
        self.s1 = nn.Sequential(_cbr(3, w), _cbr(w, 2 * w, 2))                      # 1/2
        self.s2 = nn.Sequential(_cbr(2 * w, 2 * w), _cbr(2 * w, 4 * w, 2))          # 1/4
        self.s3 = nn.Sequential(_cbr(4 * w, 4 * w, 2), _cbr(4 * w, 4 * w),
                                _cbr(4 * w, 4 * w, dilation=2))                    # 1/8
        self.head = nn.Sequential(_cbr(8 * w, 4 * w), _cbr(4 * w, 4 * w, dilation=2),
                                  nn.Conv2d(4 * w, J, 1))
        h = P // STRIDE
        c = (STRIDE * torch.arange(h, dtype=torch.float32) + STRIDE / 2 - self.pad) / self.size
        self.register_buffer("cells", c, persistent=False)

    def config(self) -> dict:
        return {"names": self.names, "size": self.size, "pad": self.pad, "width": self.width}

    def heatmaps(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) -> logits (B, J, h, h)."""
        if x.shape[-1] != self.size or x.shape[-2] != self.size:
            x = F.interpolate(x, size=(self.size, self.size), mode="bilinear",
                              align_corners=False, antialias=x.shape[-1] > self.size)
        x = F.pad(x, (self.pad,) * 4, mode="replicate")
        f2 = self.s2(self.s1(x))
        f3 = self.s3(f2)
        up = F.interpolate(f3, size=f2.shape[-2:], mode="bilinear", align_corners=False)
        return self.head(torch.cat([f2, up], 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        hm = self.heatmaps(x)
        B, J, h, w = hm.shape
        p = torch.softmax(hm.reshape(B, J, h * w).float(), -1).reshape(B, J, h, w)
        xs = (p.sum(2) * self.cells[:w]).sum(-1)
        ys = (p.sum(3) * self.cells[:h]).sum(-1)
        return torch.stack([xs, ys], -1)

    @torch.no_grad()
    def extract(self, frames, batch: int = 64, device=None) -> np.ndarray:
        """uint8 (N, H, W, 3) frames (numpy) or float (N, 3, H, W) in [0, 1] (torch) ->
        float32 (N, J, 2)."""
        was = self.training
        self.eval()
        dev = device or next(self.parameters()).device
        out = []
        n = len(frames)
        for a in range(0, n, batch):
            x = frames[a:a + batch]
            if isinstance(x, torch.Tensor):
                x = x.to(dev, torch.float32)
            else:
                from ..training.data import frames_to_tensor
                x = frames_to_tensor(np.asarray(x), dev)
            out.append(self(x).float().cpu().numpy())
        self.train(was)
        return np.concatenate(out) if out else np.zeros((0, len(self.names), 2), np.float32)


# ------------------------------------------------------------------------------- files

def save_pose(path: str, net: PoseNet, cfg, extra: dict | None = None) -> None:
    """RUN/pose.safetensors: the net's tensors under PREFIX, stage "pose", its shape in
    the metadata key "pose_config" (the one checkpoint format, core/checkpoint.py)."""
    from ..checkpoint import save_checkpoint
    tensors = {PREFIX + k: v.detach().cpu().contiguous() for k, v in net.state_dict().items()}
    meta = {"pose_config": json.dumps(net.config(), sort_keys=True), **(extra or {})}
    save_checkpoint(path, cfg, tensors, [STAGE], meta)


def load_pose(path: str, device="cpu") -> PoseNet:
    from ..checkpoint import load_checkpoint
    _, tensors, meta = load_checkpoint(path, stages_required=[STAGE])
    try:
        pc = json.loads(meta["pose_config"])
        net = PoseNet(pc["names"], int(pc["size"]), int(pc["pad"]), int(pc["width"]))
        own = {k[len(PREFIX):]: v for k, v in tensors.items() if k.startswith(PREFIX)}
        net.load_state_dict(own, strict=True)
    except (KeyError, ValueError, TypeError, RuntimeError) as e:
        raise AngieInputError(f"'{path}' holds no usable pose extractor ({type(e).__name__}); "
                              "train one with `python -m core train --stage pose`") from None
    net.extra = {k: v for k, v in meta.items() if k in ("trained_steps", "test_error", "seed")}
    return net.to(device).eval()


# ------------------------------------------------------------------------------- training

def _flip_perm(names) -> list[int]:
    """Index of each joint's mirror image (r_* <-> l_*)."""
    idx = {n: i for i, n in enumerate(names)}
    out = []
    for n in names:
        m = "l_" + n[2:] if n.startswith("r_") else "r_" + n[2:] if n.startswith("l_") else n
        out.append(idx.get(m, idx[n]))
    return out


def augment(x: torch.Tensor, joints: torch.Tensor, gen: torch.Generator, names):
    """A batch (B, 3, S, S), joints (B, J, 2) -> both augmented: a random similarity
    (scale 0.9..1.1, rotation +-8 degrees, shift +-6 % of the side, a mirror half the time
    with left and right swapped), colour (channel order a third of the time, gains,
    brightness, contrast), blur half the time (sigma 0.3..1.2 px: generated frames are
    softer than real ones) and a little noise."""
    B = x.shape[0]

    def u(lo, hi, *shape):
        return lo + (hi - lo) * torch.rand(*(shape or (B,)), generator=gen)
    s, a = u(0.9, 1.1), u(-0.14, 0.14)
    flip = torch.rand(B, generator=gen) < 0.5
    A = torch.zeros(B, 2, 2)
    A[:, 0, 0], A[:, 0, 1] = torch.cos(a) * s, -torch.sin(a) * s
    A[:, 1, 0], A[:, 1, 1] = torch.sin(a) * s, torch.cos(a) * s
    A[:, :, 0] *= torch.where(flip, -1.0, 1.0)[:, None]                 # sample at -x
    t = u(-0.12, 0.12, B, 2)                                            # grid units (2x side)
    theta = torch.cat([A, t[..., None]], -1).to(x.device)
    grid = F.affine_grid(theta, list(x.shape), align_corners=False)
    x = F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False)
    g = joints * 2.0 - 1.0                                              # grid coordinates
    g = torch.einsum("bij,bnj->bni", torch.linalg.inv(A).to(x.device), g - t[:, None].to(x.device))
    perm = torch.tensor(_flip_perm(names), device=x.device)
    g = torch.where(flip.to(x.device)[:, None, None], g[:, perm], g)
    joints = (g + 1.0) / 2.0
    # colour
    swap = torch.rand(B, generator=gen) < 1 / 3
    if swap.any():
        order = torch.stack([torch.randperm(3, generator=gen) for _ in range(B)]).to(x.device)
        xp = torch.gather(x, 1, order[:, :, None, None].expand_as(x))
        x = torch.where(swap.to(x.device)[:, None, None, None], xp, x)
    gain = u(0.85, 1.15, B, 3, 1, 1).to(x.device)
    mean = x.mean((1, 2, 3), keepdim=True)
    x = (x - mean) * u(0.8, 1.2, B, 1, 1, 1).to(x.device) + mean
    x = x * gain + u(-0.08, 0.08, B, 1, 1, 1).to(x.device)
    # blur
    sig = u(0.3, 1.2)
    k = torch.arange(-2, 3, dtype=torch.float32)
    w = torch.exp(-k[None] ** 2 / (2 * sig[:, None] ** 2))
    w = (w / w.sum(1, keepdim=True)).to(x.device)                       # (B, 5)
    blur = torch.rand(B, generator=gen) < 0.5
    if blur.any():
        S = x.shape[-1]
        xb = x.reshape(1, B * 3, S, S)
        kw = w.repeat_interleave(3, 0)
        xb = F.conv2d(F.pad(xb, (2, 2, 0, 0), mode="replicate"), kw[:, None, None, :], groups=B * 3)
        xb = F.conv2d(F.pad(xb, (0, 0, 2, 2), mode="replicate"), kw[:, None, :, None], groups=B * 3)
        x = torch.where(blur.to(x.device)[:, None, None, None], xb.reshape(B, 3, S, S), x)
    x = x + 0.01 * torch.randn(x.shape, generator=gen).to(x.device)
    return x.clamp(0.0, 1.0), joints


def train_pose(frames: list, joints: list, names, steps: int = DEFAULT_STEPS, seed: int = 0,
               batch: int = DEFAULT_BATCH, lr: float = DEFAULT_LR, progress=None, device="cpu",
               size: int = SIZE, pad: int = PAD, width: int = WIDTH, aug: bool = True) -> PoseNet:
    """Train a PoseNet on frames[i] uint8 (n_i, S, S, 3) with joints[i] (n_i, J, 2)
    (fractions of the side): frames drawn uniformly (seeded), augmented, L1 on the joint
    coordinates, Adam with a cosine schedule.  Deterministic for a seed; the global RNG
    is left untouched.  `progress(step, steps, loss)` every step."""
    from ..training.data import frames_to_tensor
    if not frames or len(frames) != len(joints):
        raise AngieInputError("the pose extractor needs frames with their 2D joints")
    lengths = np.array([len(f) for f in frames], np.float64)
    p = lengths / lengths.sum()
    rng = np.random.default_rng(seed)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        net = PoseNet(names, size, pad, width)
    gen = torch.Generator().manual_seed(seed + 1)
    net.to(device).train()
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=max(1, steps),
                                                pct_start=0.1)
    net.loss_history = []
    for step in range(1, steps + 1):
        vids = rng.choice(len(frames), size=batch, p=p)
        idx = [int(rng.integers(0, lengths[v])) for v in vids]
        x = frames_to_tensor(np.stack([np.asarray(frames[v][i]) for v, i in zip(vids, idx)]), device)
        y = torch.from_numpy(np.stack([np.asarray(joints[v][i], np.float32)
                                       for v, i in zip(vids, idx)])).to(device)
        if x.shape[-1] != size:
            x = F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False,
                              antialias=x.shape[-1] > size)
        if aug:
            x, y = augment(x, y, gen, net.names)
        loss = (net(x) - y).abs().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        net.loss_history.append(float(loss.detach()))
        if progress is not None:
            progress(step, steps, net.loss_history[-1])
    return net.eval()


def joint_error(pred, true) -> float:
    """Mean Euclidean distance between joints (..., J, 2), in the units given (fractions
    of the side here)."""
    d = np.linalg.norm(np.asarray(pred, np.float64) - np.asarray(true, np.float64), axis=-1)
    return float(d.mean()) if d.size else float("nan")


def dataset_joints(ds, every: int = 1):
    """[(video index, frames, joints)] of the videos of a ClipDataset that have joints,
    every `every`-th frame."""
    out = []
    for vi in range(len(ds.videos)):
        j = ds.joints(vi)
        if j is None:
            continue
        fr = ds.arrays(vi)[0]
        out.append((vi, fr[::every], j[::every]))
    return out


def dataset_error(net: PoseNet, ds, every: int = 1) -> dict:
    """{"error": mean joint error (fraction of the side), "per_joint": {name: error},
    "mean_pose_error": the error of always answering the mean pose of these frames,
    "frames": n} on the videos of ds that have joints; error None when none has."""
    preds, trues = [], []
    for _, fr, j in dataset_joints(ds, every):
        preds.append(net.extract(fr))
        trues.append(np.asarray(j, np.float32))
    if not preds:
        return {"error": None, "per_joint": {}, "mean_pose_error": None, "frames": 0}
    P, Y = np.concatenate(preds), np.concatenate(trues)
    per = np.linalg.norm(P - Y, axis=-1).mean(0)
    return {"error": joint_error(P, Y), "per_joint": dict(zip(net.names, map(float, per))),
            "mean_pose_error": joint_error(Y.mean(0, keepdims=True), Y), "frames": int(len(Y))}


def main(argv=None) -> int:
    from ..training.data import ClipDataset
    p = argparse.ArgumentParser(prog="python -m core.lab.pose",
                                description="The pose extractor's error on a prepared dataset "
                                            "with joints (synthetic footage).")
    p.add_argument("--pose", required=True, help="RUN/pose.safetensors")
    p.add_argument("--data", required=True)
    p.add_argument("--split", choices=("train", "test", "all"), default="test")
    p.add_argument("--every", type=int, default=1, help="every n-th frame (default 1)")
    a = p.parse_args(argv)
    try:
        net = load_pose(a.pose)
        r = dataset_error(net, ClipDataset(a.data, a.split), max(1, a.every))
    except AngieInputError as e:
        print(f"pose: error: {e}", file=sys.stderr)
        return 2
    if r["error"] is None:
        print(f"pose: no video of the {a.split} split of '{a.data}' has joints", file=sys.stderr)
        return 2
    print(f"{r['frames']} frames: mean joint error {r['error']:.4f} of the side "
          f"(mean-pose baseline {r['mean_pose_error']:.4f})")
    for n, e in r["per_joint"].items():
        print(f"  {n:12s} {e:.4f}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

