"""Training of the three ANGIE stages (and the FGD motion autoencoder).

Details: docs/ARCHITECTURE.md, "core/training/train.py".
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import sys
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from ..config import ModelConfig, load_config
from ..errors import AngieCancelled, AngieInputError

STAGE_ORDER = ("motion", "vq", "gpt", "fgd", "pose")
STAGE_ID = {s: i for i, s in enumerate(STAGE_ORDER)}
NEEDS = {"motion": (), "vq": ("motion",), "gpt": ("motion", "vq"), "fgd": ("motion",), "pose": ()}
DEFAULT_STEPS = {"motion": 20000, "vq": 20000, "gpt": 20000, "fgd": 2000, "pose": 600}
DEFAULT_BATCH = {"motion": 8, "vq": 32, "gpt": 32, "fgd": 32, "pose": 32}
PYRAMID_SCALES = (1.0, 0.5, 0.25, 0.125)
PERCEPTUAL_WEIGHT = 10.0
EQUIVARIANCE_WEIGHT = 10.0
REFINE_WEIGHT = 1.0
VQ_RESET_EVERY = 100
TPS = {"sigma_affine": 0.05, "sigma_tps": 0.005, "points_tps": 5}
CKPT_FORMAT = "angie-train-ckpt"


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


class Paused(AngieCancelled):
    """A stage stopped on request (StageRun's `cancel`) after writing its checkpoint at
    `step`; running the same command again resumes there."""

    def __init__(self, stage: str, step: int, steps: int):
        super().__init__(f"paused at train {stage} step {step} of {steps}")
        self.stage, self.step, self.steps = stage, int(step), int(steps)


def _fmt_time(s: float) -> str:
    s = max(0, int(s))
    if s >= 3600:
        return f"{s // 3600}h{(s % 3600) // 60:02d}m"
    if s >= 60:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s}s"


# ============================================================================ distributed

class Dist:
    """The torchrun environment (or a single process)."""

    def __init__(self, device_name: str):
        from ..runtime import resolve_device
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.local = int(os.environ.get("LOCAL_RANK", "0"))
        dev = resolve_device(device_name)
        if self.world > 1:
            import torch.distributed as dist
            if dev.type == "cuda":
                torch.cuda.set_device(self.local)
                dev = torch.device("cuda", self.local)
            if not dist.is_initialized():
                dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")
        self.device = dev

    @property
    def active(self) -> bool:
        return self.world > 1

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.active:
            import torch.distributed as dist
            dist.barrier()

    def broadcast_(self, tensors) -> None:
        if self.active:
            import torch.distributed as dist
            for t in tensors:
                dist.broadcast(t.data, 0)

    def close(self) -> None:
        if self.active:
            import torch.distributed as dist
            if dist.is_initialized():
                dist.destroy_process_group()


def step_seed(seed: int, stage: str, step: int, rank: int) -> int:
    return int(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, STAGE_ID[stage], int(step), int(rank)])
               .generate_state(1)[0])


# ============================================================================ losses (motion)

VGG19_LAYERS = [64, 64, "M", 128, 128, "M", 256, 256, 256, 256, "M", 512, 512, 512, 512, "M",
                512, 512, 512, 512, "M"]
# MRAA's slices of torchvision's vgg19().features: relu1_1, relu2_1, relu3_1, relu4_1, relu5_1
VGG19_SLICES = ((0, 2), (2, 7), (7, 12), (12, 21), (21, 30))


class VGG19Features(nn.Module):
    """torchvision's VGG19 `features[:30]`, built here (torchvision is not needed), returning
    the five MRAA slices; weights from a local safetensors state dict."""

    def __init__(self):
        super().__init__()
        layers, c = [], 3
        for v in VGG19_LAYERS:
            if v == "M":
                layers.append(nn.MaxPool2d(2, 2))
            else:
                layers += [nn.Conv2d(c, v, 3, padding=1), nn.ReLU(inplace=False)]
                c = v
        self.features = nn.Sequential(*layers[:30])
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1))
        for p in self.parameters():
            p.requires_grad_(False)

    @classmethod
    def from_file(cls, path: str) -> "VGG19Features":
        from safetensors import SafetensorError
        from safetensors.torch import load_file
        if not os.path.isfile(path):
            raise AngieInputError(f"--vgg19 '{path}' is not a file; give a VGG19 state dict in "
                                  "safetensors format, or leave the option out for the fallback loss")
        try:
            sd = load_file(path)
        except (SafetensorError, OSError, Exception) as e:  # noqa: BLE001
            raise AngieInputError(f"--vgg19 '{path}' is not a readable safetensors file "
                                  f"({type(e).__name__}); convert the torchvision weights to "
                                  "safetensors (no pickle is ever loaded)") from None
        m = cls()
        own = m.features.state_dict()
        got = {}
        for k in own:
            for cand in (f"features.{k}", k, f"vgg19.features.{k}"):
                if cand in sd:
                    got[k] = sd[cand]
                    break
        missing = [k for k in own if k not in got]
        bad = [k for k in got if tuple(got[k].shape) != tuple(own[k].shape)]
        if missing or bad:
            raise AngieInputError(f"--vgg19 '{path}' is not a torchvision VGG19 state dict "
                                  f"(missing {missing[:2]}, wrong shape {bad[:2]}); expected "
                                  "features.0.weight (64, 3, 3, 3) ...")
        m.features.load_state_dict({k: v.float() for k, v in got.items()})
        return m.eval()

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = (x - self.mean) / self.std
        out = []
        for a, b in VGG19_SLICES:
            for i in range(a, b):
                x = self.features[i](x)
            out.append(x)
        return out


class RandomTPS:
    """MRAA's random transform (affine + thin-plate spline) for the equivariance losses.
    warp(z) = A z + b + sum_i c_i r_i^2 log(r_i + 1e-6), r_i = |z - p_i|_1 (the TPS term
    is added to both coordinates, as in MRAA/FOMM); the Jacobian is analytic."""

    def __init__(self, bs: int, device, generator: torch.Generator, sigma_affine: float,
                 sigma_tps: float, points_tps: int):
        noise = torch.randn(bs, 2, 3, generator=generator) * sigma_affine
        self.theta = (noise + torch.eye(2, 3)).to(device)
        g = torch.linspace(-1.0, 1.0, points_tps)
        cp = torch.stack([g.view(1, -1).expand(points_tps, -1), g.view(-1, 1).expand(-1, points_tps)], -1)
        self.cp = cp.reshape(-1, 2).to(device)
        self.c = (torch.randn(bs, 1, points_tps ** 2, generator=generator) * sigma_tps).to(device)

    def warp(self, z: torch.Tensor) -> torch.Tensor:
        """z (B, N, 2) -> (B, N, 2)."""
        A, b = self.theta[:, :, :2], self.theta[:, :, 2]
        out = torch.einsum("bij,bnj->bni", A, z) + b[:, None, :]
        d = (z[:, :, None, :] - self.cp[None, None]).abs().sum(-1)         # (B, N, P)
        f = (d ** 2 * torch.log(d + 1e-6) * self.c).sum(-1, keepdim=True)  # (B, N, 1)
        return out + f

    def jacobian(self, z: torch.Tensor) -> torch.Tensor:
        """d warp / d z at z (B, N, 2) -> (B, N, 2, 2)."""
        A = self.theta[:, :, :2]
        diff = z[:, :, None, :] - self.cp[None, None]                      # (B, N, P, 2)
        d = diff.abs().sum(-1)
        gp = 2.0 * d * torch.log(d + 1e-6) + d ** 2 / (d + 1e-6)          # g'(d)
        grad = ((self.c * gp)[..., None] * torch.sign(diff)).sum(2)        # (B, N, 2)
        return A[:, None] + grad[:, :, None, :]

    def transform_frame(self, frame: torch.Tensor) -> torch.Tensor:
        from ..regions import ALIGN_CORNERS, make_grid
        b, _, h, w = frame.shape
        grid = make_grid(h, w, frame.device, frame.dtype).reshape(1, h * w, 2).expand(b, -1, -1)
        grid = self.warp(grid).view(b, h, w, 2)
        return F.grid_sample(frame, grid, mode="bilinear", padding_mode="reflection",
                             align_corners=ALIGN_CORNERS)


def _grad_l1(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    dxa, dxb = a[..., :, 1:] - a[..., :, :-1], b[..., :, 1:] - b[..., :, :-1]
    dya, dyb = a[..., 1:, :] - a[..., :-1, :], b[..., 1:, :] - b[..., :-1, :]
    return (dxa - dxb).abs().mean() + (dya - dyb).abs().mean()


class MotionStage(nn.Module):
    """Region predictor + flow + generator with MRAA's training losses."""

    def __init__(self, model, vgg: VGG19Features | None = None, part_weight: float = 0.0,
                 heatmap_weight: float = 0.0, mask_weight: float = 0.0, occlusion_weight: float = 0.0,
                 warp_weight: float = 0.0, occlusion_tolerance: int = 0, hand_weight: float = 0.0,
                 freeze_regions: bool = False):
        super().__init__()
        from ..models.hourglass import AntiAliasInterpolation2d
        self.hand_weight = float(hand_weight)
        self.freeze_regions = bool(freeze_regions)
        if self.freeze_regions:
            model.region_predictor.requires_grad_(False)
        self.occlusion_weight = float(occlusion_weight)
        self.occlusion_tolerance = int(occlusion_tolerance)
        self.warp_weight = float(warp_weight)
        self.part_weight = float(part_weight)
        self.heatmap_weight = float(heatmap_weight)
        self.mask_weight = float(mask_weight)
        self.region_predictor = model.region_predictor
        self.flow = model.flow
        self.generator = model.generator
        self.vgg = vgg
        size = model.cfg.image_size
        scales = [s for s in PYRAMID_SCALES if vgg is None or size * s >= 16]
        self.scales = scales
        self.pyramid = nn.ModuleList(AntiAliasInterpolation2d(3, s) for s in scales)

    def train(self, mode: bool = True):
        super().train(mode)
        if self.freeze_regions:         # its batch-norm statistics are the regions' too
            self.region_predictor.eval()
        return self

    def forward(self, source: torch.Tensor, driving: torch.Tensor, tps: RandomTPS, parts=None,
                hands=None):
        """`parts`: None, or the part centres (source, driving) (B, P, 2) of the part prior
        (parts.py), which adds part_weight x its L1 on the first P region means, and with
        heatmap_weight or mask_weight the parts' bone points (source, driving) (B, P, n, 2)
        after them: heatmap_weight x the KL of the heatmaps to the targets they make,
        mask_weight x the cross-entropy of the flow's masks on the driving bones' pixels.
        `hands`: None, or the hands' bones (source, driving) (B, H, 2, 2) of parts.hand_l1,
        which adds hand_weight x that L1."""
        from ..regions import inv2x2
        want_log = parts is not None and self.heatmap_weight > 0
        src = self.region_predictor(source, log_heatmap=want_log)
        drv = self.region_predictor(driving, log_heatmap=want_log)
        flow_out = self.flow(source, {"mu": drv["mu"], "cov": drv["cov"]}, src)
        pred = self.generator(source, flow_out["flow"], flow_out["occlusion"])
        perc = pred.new_zeros(())
        for down in self.pyramid:
            p, g = down(pred), down(driving)
            if self.vgg is not None:
                fp, fg = self.vgg(p), self.vgg(g)
                for a, b in zip(fp, fg):
                    perc = perc + PERCEPTUAL_WEIGHT * (a - b.detach()).abs().mean()
            else:
                perc = perc + PERCEPTUAL_WEIGHT * ((p - g).abs().mean() + _grad_l1(p, g))
        transformed = tps.transform_frame(driving)
        tr = self.region_predictor(transformed)
        eq_shift = (drv["mu"] - tps.warp(tr["mu"])).abs().mean()
        a_tr = torch.matmul(tps.jacobian(tr["mu"]), tr["affine"])
        value = torch.matmul(inv2x2(drv["affine"]), a_tr)
        value = value * torch.sign(value[..., 0:1, 0:1])
        eye = torch.eye(2, device=value.device, dtype=value.dtype)
        eq_affine = (eye - value).abs().mean()
        loss = perc + EQUIVARIANCE_WEIGHT * (eq_shift + eq_affine)
        l1 = (pred.detach() - driving).abs().mean()
        out = {"perceptual": perc.detach(), "eq_shift": eq_shift.detach(),
               "eq_affine": eq_affine.detach(), "l1": l1}
        err = None                  # the warp's error, warped once for both terms
        if self.warp_weight > 0:
            err = warp_error(source, driving, flow_out["flow"], flow_out["occlusion_logits"].shape[2:])
            wl = warp_l1(source, driving, flow_out["flow"], None, err=err)
            loss = loss + self.warp_weight * wl
            out["warp"] = wl.detach()
        if self.occlusion_weight > 0:
            bce = occlusion_target_loss(flow_out["occlusion_logits"], source, driving, flow_out["flow"], err=err,
                                        tolerance=self.occlusion_tolerance)
            loss = loss + self.occlusion_weight * bce
            out["occlusion"] = bce.detach()
        if hands is not None and self.hand_weight > 0:
            from .parts import hand_l1
            hl = hand_l1(pred, driving, hands[0], hands[1])
            loss = loss + self.hand_weight * hl
            out["hands"] = hl.detach()
        if parts is not None:
            from .parts import part_heatmap_loss, part_prior_loss
            prior = 0.5 * (part_prior_loss(src["mu"], parts[0]) + part_prior_loss(drv["mu"], parts[1]))
            loss = loss + self.part_weight * prior
            out["part_prior"] = prior.detach()
            if want_log:
                kl = 0.5 * (part_heatmap_loss(src["log_heatmap"], parts[2])
                            + part_heatmap_loss(drv["log_heatmap"], parts[3]))
                loss = loss + self.heatmap_weight * kl
                out["part_heatmap"] = kl.detach()
            if self.mask_weight > 0:
                from .parts import part_mask_loss
                ce = part_mask_loss(flow_out["mask_logits"], parts[3])
                loss = loss + self.mask_weight * ce
                out["part_mask"] = ce.detach()
        return loss, out


#: mean absolute RGB error (0..1, at the occlusion map's resolution) above which the warped
#: source counts as wrong there: occlusion_target_loss's target is 0 (to be inpainted)
OCCLUSION_TAU = 0.1


def _pooled_warp(source, driving, flow, size):
    """(source warped by the flow, driving frame), both averaged down to `size` (h, w)."""
    from ..regions import warp
    return F.adaptive_avg_pool2d(warp(source, flow), size), F.adaptive_avg_pool2d(driving, size)


def warp_error(source: torch.Tensor, driving: torch.Tensor, flow: torch.Tensor, size) -> torch.Tensor:
    """|source warped by the flow - driving frame|, both averaged down to `size` (h, w):
    (B, 3, h, w), differentiable in the flow; what occlusion_target_loss and warp_l1 read."""
    w, d = _pooled_warp(source, driving, flow, size)
    return (w - d).abs()


def occlusion_target(source: torch.Tensor, driving: torch.Tensor, flow: torch.Tensor, size,
                     err: torch.Tensor | None = None, tolerance: int = 0) -> torch.Tensor:
    """Where the source warped by the (detached) flow shows the driving frame, at `size`:
    (B, 1, h, w), 1 where they agree within OCCLUSION_TAU, 0 where they do not (a limb
    that moved away leaves its old place in the warp, and the map is to hand that place
    to the generator's decoder).  `err`: warp_error at `size`, when the caller has it.
    `tolerance` (map pixels): a pixel agrees when the warp shows the driving pixel
    anywhere within that distance, so a hand the flow carries a pixel or two short stays
    warped rather than handed to the decoder, which draws a small part as a smear; a
    ghost wider than the tolerance still disagrees."""
    with torch.no_grad():
        if tolerance > 0:
            e = _shifted_error(source, driving, flow.detach().float(), size, tolerance)
        else:
            if err is None:
                err = warp_error(source, driving, flow.detach().float(), size)
            e = err.detach().mean(1, keepdim=True)
        return (e < OCCLUSION_TAU).float()


def occlusion_target_loss(occ_logits: torch.Tensor, source: torch.Tensor, driving: torch.Tensor,
                          flow: torch.Tensor, err: torch.Tensor | None = None,
                          tolerance: int = 0) -> torch.Tensor:
    """Binary cross-entropy of the occlusion map (logits (B, 1, h, w)) against
    occlusion_target.  Without it the map saturated at 1 everywhere (min 0.96-0.98 on
    held-out frames of the shipped small model), every frame was the warped source, and
    a moved arm left a ghost behind."""
    target = occlusion_target(source, driving, flow, occ_logits.shape[2:], err, tolerance)
    return F.binary_cross_entropy_with_logits(occ_logits, target.to(occ_logits.dtype))


def _shifted_error(source, driving, flow, size, r: int) -> torch.Tensor:
    """min over shifts |d| <= r (map pixels, each axis) of the mean RGB error between the
    shifted warped source and the driving frame at `size`: (B, 1, h, w)."""
    w, d = _pooled_warp(source, driving, flow, size)
    w = F.pad(w, (r, r, r, r), mode="replicate")
    h, wd = d.shape[2:]
    best = None
    for dy in range(2 * r + 1):
        for dx in range(2 * r + 1):
            e = (w[..., dy:dy + h, dx:dx + wd] - d).abs().mean(1, keepdim=True)
            best = e if best is None else torch.minimum(best, e)
    return best


def warp_l1(source: torch.Tensor, driving: torch.Tensor, flow: torch.Tensor, size,
            err: torch.Tensor | None = None) -> torch.Tensor:
    """L1 between the source warped by the flow and the driving frame, both averaged down
    to the flow's `size`: a signal to the flow (masks, regions) wherever it is wrong, also
    where the occlusion map has handed the pixels to the decoder and the reconstruction
    no longer reaches the flow.  `err`: warp_error, when the caller has it already."""
    return (warp_error(source, driving, flow, size) if err is None else err).mean()


def trajectory_l1(recon: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """L1 between the cumulative sums over time (B, C, T) of two delta streams, from
    frame 1 on (frame 0's delta is ignored, as regions.from_deltas does): the error of
    the motion pattern a decoded clip gives, drift included."""
    return (torch.cumsum(recon[..., 1:], -1) - torch.cumsum(target[..., 1:], -1)).abs().mean()


class VQStage(nn.Module):
    def __init__(self, model, traj_weight: float = 0.0):
        super().__init__()
        self.vq = model.vq
        self.traj_weight = float(traj_weight)

    def forward(self, d_mu, d_L):
        out = self.vq(d_mu, d_L)
        p = out["parts"]
        loss = out["loss"]
        traj = (trajectory_l1(out["norm_recon_mu"], out["norm_mu"])
                + trajectory_l1(out["norm_recon_L"], out["norm_L"]))
        if self.traj_weight:
            loss = loss + self.traj_weight * traj
        return loss, {"recon_mu": p["recon_mu"], "recon_L": p["recon_L"], "traj": traj.detach(),
                      "ppl_mu": p["perplexity_mu"], "ppl_L": p["perplexity_L"]}


class GPTStage(nn.Module):
    def __init__(self, model):
        super().__init__()
        self.gpt = model.gpt
        self.refine = model.refine

    def forward(self, codes_mu, codes_L, onset, ref, mfcc, residual):
        ce = self.gpt.loss(codes_mu, codes_L, onset, ref)
        refine_l1 = self.refine.loss(mfcc, residual)   # on the refinement windows (see make_batch)
        return ce + REFINE_WEIGHT * refine_l1, {"ce": ce.detach(), "refine_l1": refine_l1.detach()}


# ============================================================================ motion cache

def _tensor_digest(tensors: dict) -> str:
    h = hashlib.sha256()
    for k in sorted(tensors):
        t = tensors[k].detach().cpu().contiguous()
        h.update(k.encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.numpy().tobytes() if t.dtype != torch.bfloat16 else t.float().numpy().tobytes())
    return h.hexdigest()


def _dataset_digest(ds) -> str:
    items = [(v["id"], v["n_frames"]) for v in ds.videos]
    return hashlib.sha256(json.dumps([ds.data_dir and os.path.abspath(ds.data_dir), items]).encode()).hexdigest()


@torch.no_grad()
def extract_motion(model, ds, device, batch: int = 64, progress=None) -> dict:
    """{video id: (mu (T, K, 2), Lp (T, K, 3))} of every frame by the region predictor."""
    from .data import frames_to_tensor
    rp = model.region_predictor
    was = rp.training
    rp.eval()
    out = {}
    total = sum(v["n_frames"] for v in ds.videos)
    done = 0
    t0 = time.monotonic()
    last = 0.0
    for vi, v in enumerate(ds.videos):
        fr = ds.arrays(vi)[0]
        mus, Ls = [], []
        for a in range(0, fr.shape[0], batch):
            x = frames_to_tensor(np.asarray(fr[a:a + batch]), device)
            r = rp(x)
            mus.append(r["mu"].float().cpu().numpy())
            Ls.append(r["Lp"].float().cpu().numpy())
            done += x.shape[0]
            now = time.monotonic()
            if progress and (now - last > 5.0 or done == total):
                last = now
                progress(done, total, now - t0)
        out[v["id"]] = (np.concatenate(mus), np.concatenate(Ls))
    rp.train(was)
    return out


def motion_cache(model, ds, run_dir: str, dist: Dist, key: str) -> dict:
    """The cached motion of ds's videos (RUN/motion_cache.npz), extracted when missing or
    made by other stage-1 weights or another dataset."""
    path = os.path.join(run_dir, "motion_cache.npz")

    def read():
        try:
            with np.load(path, allow_pickle=False) as z:
                if str(z["key"]) != key:
                    return None
                return {v["id"]: (z[f"{v['id']}/mu"], z[f"{v['id']}/Lp"]) for v in ds.videos}
        except (OSError, KeyError, ValueError):
            return None

    got = read() if os.path.exists(path) else None
    if got is not None:
        return got
    if dist.main:
        _log(f"train: extracting the motion of {len(ds.videos)} training videos with the stage-1 "
             f"region predictor -> {path}")

        def prog(done, total, el):
            _log(f"train: motion extraction {done}/{total} frames ({done / max(el, 1e-9):.0f} fps)")
        m = extract_motion(model, ds, dist.device, progress=prog)
        arrays = {"key": np.array(key)}
        for vid, (mu, Lp) in m.items():
            arrays[f"{vid}/mu"] = mu
            arrays[f"{vid}/Lp"] = Lp
        tmp = path + f".tmp-{os.getpid()}.npz"
        np.savez(tmp, **arrays)
        os.replace(tmp, path)
    dist.barrier()
    got = read()
    if got is None:
        raise RuntimeError(f"motion cache {path} could not be read back")
    return got


# ============================================================================ checkpoints

def _flatten_optimizer(opt: torch.optim.Optimizer) -> tuple[dict, dict]:
    sd = opt.state_dict()
    tensors, scalars = {}, {}
    for idx, st in sd["state"].items():
        for k, v in st.items():
            if isinstance(v, torch.Tensor):
                tensors[f"optim.{idx}.{k}"] = v.detach().cpu().contiguous()
            else:
                scalars[f"{idx}.{k}"] = v
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def _unflatten_optimizer(opt: torch.optim.Optimizer, tensors: dict, meta: dict) -> None:
    state: dict = {}
    for name, t in tensors.items():
        if not name.startswith("optim."):
            continue
        _, idx, k = name.split(".", 2)
        state.setdefault(int(idx), {})[k] = t
    for key, v in meta.get("scalars", {}).items():
        idx, k = key.split(".", 1)
        state.setdefault(int(idx), {})[k] = v
    opt.load_state_dict({"state": state, "param_groups": meta["param_groups"]})


def _rng_tensors() -> dict:
    out = {"rng.torch": torch.get_rng_state().clone()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        out["rng.cuda"] = torch.cuda.get_rng_state().clone()
    st = np.random.get_state()
    out["rng.numpy"] = torch.from_numpy(np.frombuffer(
        json.dumps([st[0], st[1].tolist(), int(st[2]), int(st[3]), float(st[4])]).encode(),
        np.uint8).copy())
    return out


def _restore_rng(tensors: dict) -> None:
    if "rng.torch" in tensors:
        torch.set_rng_state(tensors["rng.torch"].to(torch.uint8))
    if "rng.cuda" in tensors and torch.cuda.is_available():
        torch.cuda.set_rng_state(tensors["rng.cuda"].to(torch.uint8))
    if "rng.numpy" in tensors:
        a = json.loads(bytes(tensors["rng.numpy"].numpy()).decode())
        np.random.set_state((a[0], np.array(a[1], np.uint32), a[2], a[3], a[4]))


def save_train_ckpt(path: str, cfg: ModelConfig, stage: str, module_state: dict,
                    opt: torch.optim.Optimizer, step: int, opts: dict, scaler=None) -> None:
    from ..checkpoint import save_checkpoint
    tensors = {f"model.{k}": v.detach().cpu().contiguous() for k, v in module_state.items()}
    ot, om = _flatten_optimizer(opt)
    tensors.update(ot)
    tensors.update(_rng_tensors())
    extra = {"kind": CKPT_FORMAT, "stage": stage, "step": str(int(step)),
             "options": json.dumps(opts, sort_keys=True), "optimizer": json.dumps(om)}
    if scaler is not None and scaler.is_enabled():      # fp16's loss scale, for an exact resume
        extra["grad_scaler"] = json.dumps(scaler.state_dict())
    save_checkpoint(path, cfg, tensors, [stage], extra)


def load_train_ckpt(path: str):
    from safetensors import safe_open
    from safetensors.torch import load_file
    try:
        with safe_open(path, framework="pt") as f:
            meta = f.metadata() or {}
        tensors = load_file(path)
    except Exception as e:  # noqa: BLE001
        raise AngieInputError(f"training checkpoint '{path}' is damaged ({type(e).__name__}); "
                              "delete it to start the stage again") from None
    if meta.get("kind") != CKPT_FORMAT:
        raise AngieInputError(f"'{path}' is not a training checkpoint of this trainer; delete it "
                              "to start the stage again")
    return meta, tensors


def ref_stats(motion: dict, ds) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-channel mean and std (5K,) of the regions (mu, Lp) of every frame of ds's
    videos: the standardisation of the GPT's reference condition."""
    x = np.concatenate([np.concatenate([np.asarray(motion[v["id"]][0], np.float64),
                                        np.asarray(motion[v["id"]][1], np.float64)], -1)
                        .reshape(len(motion[v["id"]][0]), -1) for v in ds.videos])
    return torch.from_numpy(x.mean(0)).float(), torch.from_numpy(x.std(0)).float()


def delta_std(motion: dict, ds) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-channel standard deviation of the frame-to-frame deltas of the cached motion
    of ds's videos: (2K,) for d_mu, (3K,) for d_L, in the channel order of
    StageRun._deltas (region-major).  The VQ's normalisation."""
    d_mu, d_L = [], []
    for v in ds.videos:
        mu, Lp = motion[v["id"]]
        d_mu.append(np.diff(np.asarray(mu, np.float64), axis=0).reshape(len(mu) - 1, -1))
        d_L.append(np.diff(np.asarray(Lp, np.float64), axis=0).reshape(len(Lp) - 1, -1))
    return (torch.from_numpy(np.concatenate(d_mu).std(axis=0)).float(),
            torch.from_numpy(np.concatenate(d_L).std(axis=0)).float())


# ============================================================================ the loop

def vq_streams(mu: torch.Tensor, Lp: torch.Tensor):
    """Motion (B, T, K, 2), (B, T, K, 3) -> the VQ's channels-first delta streams
    d_mu (B, 2K, T), d_L (B, 3K, T)."""
    from ..regions import to_deltas
    d_mu, d_L = to_deltas(mu, Lp)
    B, T, K = mu.shape[:3]
    return d_mu.reshape(B, T, 2 * K).transpose(1, 2).contiguous(), \
        d_L.reshape(B, T, 3 * K).transpose(1, 2).contiguous()


@torch.no_grad()
def refine_target(vq, mu: torch.Tensor, Lp: torch.Tensor, anchor_s: float):
    """GT motion (B, T, K, 2), (B, T, K, 3) -> (codes_mu, codes_L (B, T/8), residual
    (B, T, K, 5)): the VQ codes of the motion's deltas and GT - pattern, the pattern being
    the cumulative sum from the GT first frame of the VQ-decoded deltas of those codes
    (what motion.predict_motion computes from codes before it adds the refinement),
    with the model's drift anchor `anchor_s` (cfg.refine.anchor_s, as inference sums)."""
    from ..framerate import NATIVE_FPS
    from ..regions import anchor_decay, from_deltas
    B, T, K = mu.shape[:3]
    d_mu, d_L = vq_streams(mu, Lp)
    codes_mu, codes_L = vq.encode_codes(d_mu, d_L)
    r_mu, r_L = vq.decode_codes(codes_mu, codes_L)
    r_mu = r_mu.transpose(1, 2).reshape(B, T, K, 2)
    r_L = r_L.transpose(1, 2).reshape(B, T, K, 3)
    p_mu, p_L = from_deltas(r_mu, r_L, mu[:, 0], Lp[:, 0], decay=anchor_decay(anchor_s, NATIVE_FPS))
    return codes_mu, codes_L, torch.cat([mu - p_mu, Lp - p_L], dim=-1)


#: the stages trained in bf16 autocast where the hardware has it: the image networks (the VQ
#: stage's conv1d ran 5x slower under bf16 autocast on the AMX CPU, so it stays fp32)
CONV_STAGES = ("motion",)


def train_autocast(stage: str, device: torch.device, precision: str = "auto"):
    """The forward and loss of a training step: bf16 (fp16) autocast for the image stage
    where the hardware has it ("auto": bf16 on a GPU and on a CPU whose oneDNN has bf16
    arithmetic, render.resolve_precision), or when asked for ("bf16"); the weights,
    gradients and the Adam state stay fp32 (autocast casts per op), as do the region
    maths, flow and losses."""
    import contextlib
    from ..render import resolve_precision
    p = resolve_precision(device, precision or "auto")
    if p == "fp16" and device.type != "cuda":
        raise AngieInputError("training precision 'fp16' needs a GPU; choose auto, fp32 or bf16")
    if stage not in CONV_STAGES or p == "fp32":
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=torch.bfloat16 if p == "bf16" else torch.float16)


def stage_layout(stage: str, module: nn.Module) -> nn.Module:
    """The image stage's weights channels-last, the layout of its batches (frames_to_tensor
    gives a permuted NHWC array) and of oneDNN's fastest kernels, fp32 and bf16 alike
    (measured on the AMX CPU, small preset, stage 1: fp32 1.27 -> 1.07 CPU s per step).
    The parameters stay the same objects, so an optimizer made before keeps them."""
    if stage in CONV_STAGES:
        module.to(memory_format=torch.channels_last)
    return module


def grad_scaler(ctx, device: torch.device):
    """The loss scaling that fp16 autocast needs (its gradients underflow otherwise); bf16
    and fp32 need none, and a disabled scaler passes the loss and the step through."""
    fp16 = isinstance(ctx, torch.autocast) and ctx.fast_dtype == torch.float16
    return torch.amp.GradScaler(device.type, enabled=fp16)


class _Prefetch:
    """`inputs(step)` of a training loop, the next step's made in a thread while a step
    trains, so a GPU does not wait for frames read and decoded from the disk (the
    DataLoader's job; one thread is enough for one batch per step).  A batch depends on
    its step's seed only, so it is the same with or without the thread.  `on` False: made
    in the loop."""

    def __init__(self, make, start: int, stop: int, on: bool):
        self.make, self.stop = make, stop
        self.pool = None
        self.ahead = None                 # (step, future) of the batch being made
        if on:
            from concurrent.futures import ThreadPoolExecutor
            self.pool = ThreadPoolExecutor(1, thread_name_prefix="angie-batches")

    def __enter__(self):
        return self

    def __call__(self, step: int):
        if self.pool is None:
            return self.make(step)
        ahead, self.ahead = self.ahead, None
        fut = ahead[1] if ahead and ahead[0] == step else self.pool.submit(self.make, step)
        if step + 1 < self.stop:
            self.ahead = (step + 1, self.pool.submit(self.make, step + 1))
        return fut.result()

    def __exit__(self, *exc):
        if self.pool is not None:
            if self.ahead:
                self.ahead[1].cancel()
            self.pool.shutdown(wait=True)
        return False


class StageRun:
    """One stage's run: data, model, optimizer, resume, the step loop and the files.

    A subclass per stage says what differs: its default learning rate and schedule,
    what trains (`setup`), the batches (`make_batch`) and work after a step."""

    stage = ""
    #: make the next step's batch in a thread while a step trains (_Prefetch); only for
    #: stages whose batches use nothing but their step's generators and the data
    PREFETCH = False
    #: option keys a checkpoint must share with the run that resumes it
    RESUME_KEYS = ("stage", "seed", "batch", "world_size", "config", "vgg19", "data", "init_model")

    def __init__(self, cfg: ModelConfig, data: str, run: str, steps: int, batch: int,
                 lr: float | None, seed: int, dist: Dist, ckpt_every: int, vgg19: str | None = None,
                 stages_from: str | None = None, log_every: float = 10.0, precision: str = "auto",
                 init_model: str | None = None, on_step=None, cancel=None, compile: bool = False,
                 stop_after: int = 0):
        """`stages_from`: a model file holding the earlier stages (--from); `init_model`: a
        model whose weights of this stage the training starts from (--init-from, fine-
        tuning); `compile`: the image stage's step through torch.compile, eager if that
        fails (`_forward`); `on_step(done, steps, loss, seconds, done_here)` is called after every step
        (seconds and done_here: since this process started the stage);
        `cancel` (a threading.Event): when set, the run writes its checkpoint at the next
        step boundary and raises Paused; `stop_after`: likewise after that many steps (0:
        never), the schedule staying that of `steps` (a probe whose run goes on exactly).
        Every stretch of steps writes its speed to STAGE/speed.json (`speed`)."""
        self.precision = precision
        self.compile = bool(compile)
        self.cfg, self.data, self.run = cfg, data, run
        self.steps, self.batch, self.seed = int(steps), int(batch), int(seed)
        self.lr = float(lr if lr is not None else self.default_lr(cfg))
        self.dist, self.ckpt_every, self.vgg19 = dist, int(ckpt_every), vgg19
        self.stages_from = stages_from
        self.init_model = init_model
        self.on_step, self.cancel = on_step, cancel
        if stop_after < 0:
            raise AngieInputError("--stop-after must not be negative")
        self.stop_after = int(stop_after)
        self.log_every = log_every
        self.stage_dir = os.path.join(run, self.stage)
        self.ckpt_path = os.path.join(self.stage_dir, "ckpt.safetensors")
        self.final_path = os.path.join(run, f"{self.stage}.safetensors")
        self.opts = {"stage": self.stage, "seed": self.seed, "batch": self.batch, "world_size": dist.world,
                     "config": cfg.to_json(), "vgg19": bool(vgg19), "data": None,
                     "init_model": file_digest(init_model) if init_model else None,
                     "init_name": os.path.basename(init_model) if init_model else None}

    # --- what a stage says ------------------------------------------------------------
    @staticmethod
    def default_lr(cfg: ModelConfig) -> float:
        return 1e-3

    def lr_factor(self, step: int) -> float:
        return 1.0

    @classmethod
    def options_from_args(cls, a) -> dict:
        """The stage's own keyword options from the command line."""
        return {}

    def setup(self, model) -> tuple[nn.Module, torch.optim.Optimizer]:
        raise NotImplementedError

    def make_batch(self, step: int, rng: np.random.Generator, gen: torch.Generator):
        raise NotImplementedError

    def after_step(self, step: int, batch, gen: torch.Generator) -> None:
        pass

    def optimizer_step(self, step: int) -> None:
        self.scaler.step(self.opt)
        self.scaler.update()

    def header_extra(self) -> dict:
        """What the stage file's header says beyond the common keys (strings)."""
        return {}

    # --- models -------------------------------------------------------------------------
    def build_model(self):
        from ..models.angie import Angie, load_model
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)
            model = Angie(self.cfg)
        self.opts["inputs"] = {}
        for need in NEEDS[self.stage]:
            path = self._stage_file(need)
            self.opts["inputs"][need] = file_digest(path)
            m = load_model(path, stages_required=[need])
            if m.cfg.to_json() != self.cfg.to_json():
                raise AngieInputError(f"'{path}' was trained with another config than "
                                      f"'{self.cfg.name}'; train every stage with the same --config")
            model.load_state_dict(m.stage_state([need]), strict=False)
        if self.init_model:
            # fine-tuning: this stage starts from the init model's weights and buffers (its
            # normalisations too: setup measures them only for a stage trained from scratch)
            check_init_model(self.init_model, self.cfg, [self.stage])
            m = load_model(self.init_model, stages_required=[self.stage])
            model.load_state_dict(m.stage_state([self.stage]), strict=False)
        return model.to(self.dist.device)

    def _stage_file(self, need: str) -> str:
        if self.stages_from:
            from ..checkpoint import read_header, stages_of
            meta, _ = read_header(self.stages_from)
            if need in stages_of(meta):
                return self.stages_from
        path = os.path.join(self.run, f"{need}.safetensors")
        if not os.path.exists(path):
            raise AngieInputError(f"stage '{self.stage}' needs the trained '{need}' stage: "
                                  f"'{path}' does not exist; run `python -m core train --stage "
                                  f"{need}` first (same --out) or give --from MODEL")
        return path

    def _dataset(self):
        from .data import ClipDataset
        ds = ClipDataset(self.data, "train", self.cfg)
        if len(ds) == 0:
            raise AngieInputError(f"dataset '{self.data}' has no training clips of "
                                  f"{self.cfg.clip_frames} frames")
        self.ds = ds
        self.opts["data"] = _dataset_digest(ds)
        return ds

    # --- the run ------------------------------------------------------------------------
    def execute(self) -> dict:
        self._dataset()
        self.model = self.build_model()
        module, opt = self.setup(self.model)
        dev = self.dist.device
        stage_layout(self.stage, module.to(dev).train())
        self.module, self.opt, self.stages = module, opt, [self.stage]
        self.scaler = grad_scaler(train_autocast(self.stage, dev, self.precision), dev)
        start = self._resume()
        net = module
        if self.dist.active:
            from torch.nn.parallel import DistributedDataParallel as DDP
            net = DDP(module, device_ids=[dev.index] if dev.type == "cuda" else None)
        self.net = self.eager = net
        if self.compile and self.stage in CONV_STAGES:
            self.net = torch.compile(net)
        info = self._loop(start)
        self._finish()
        return info

    def _state(self) -> dict:
        return self.model.stage_state(self.stages)

    def _resume(self) -> int:
        if not os.path.exists(self.ckpt_path):
            return 0
        meta, tensors = load_train_ckpt(self.ckpt_path)
        old = json.loads(meta.get("options", "{}"))
        refuse_other_init(self.ckpt_path, self.stage_dir, old, self.opts)
        if old.get("inputs") != self.opts.get("inputs"):
            if self.dist.main:
                _log(f"train {self.stage}: {self.ckpt_path} was trained from other earlier-stage "
                     "files; starting this stage over")
            self.dist.barrier()
            if self.dist.main:
                os.remove(self.ckpt_path)
            return 0
        for k in self.RESUME_KEYS:
            if old.get(k) != self.opts.get(k):
                raise AngieInputError(f"'{self.ckpt_path}' was made with other options ({k}: "
                                      f"{str(old.get(k))[:60]} vs {str(self.opts.get(k))[:60]}); use the "
                                      f"same options to resume, or delete '{self.stage_dir}' to start over")
        state = {k[len("model."):]: v for k, v in tensors.items() if k.startswith("model.")}
        if set(state) != set(self._state()):
            raise AngieInputError(f"'{self.ckpt_path}' does not match the model; delete it to start over")
        self.model.load_state_dict(state, strict=False)
        _unflatten_optimizer(self.opt, tensors, json.loads(meta["optimizer"]))
        if self.scaler.is_enabled() and meta.get("grad_scaler"):
            self.scaler.load_state_dict(json.loads(meta["grad_scaler"]))
        _restore_rng(tensors)
        step = int(meta["step"])
        if self.dist.main:
            _log(f"train {self.stage}: resuming from {self.ckpt_path} at step {step}")
        return step

    def _save_ckpt(self, step: int) -> None:
        self._sync_buffers()
        if self.dist.main:
            os.makedirs(self.stage_dir, exist_ok=True)
            save_train_ckpt(self.ckpt_path, self.cfg, self.stage, self._state(), self.opt, step, self.opts,
                            self.scaler)
        self.dist.barrier()

    def _sync_buffers(self) -> None:
        if self.dist.active:
            self.dist.broadcast_([b for b in self.module.buffers()])

    def _finish(self) -> None:
        from ..models.angie import save_model
        self._sync_buffers()
        if self.dist.main:
            save_model(self.model, self.final_path, stages=self.stages,
                       extra={"trained_steps": str(self.steps), "seed": str(self.seed),
                              "batch": str(self.batch), "world_size": str(self.dist.world),
                              "final_loss": f"{self.last_loss:.6g}",
                              "inputs": json.dumps(self.opts.get("inputs", {}), sort_keys=True),
                              "init_model": self.opts["init_model"] or "", **self.header_extra()})
            _log(f"train {self.stage}: wrote {self.final_path}")
        self.dist.barrier()

    def _pause(self, step: int, start: int) -> None:
        """Stop at the boundary before `step`: the state is that of `step` finished steps
        (BatchNorm and VQ buffers included: nothing of step + 1 has run), which the
        checkpoint keeps (unless it already holds exactly that)."""
        if step > start and step % self.ckpt_every != 0:
            self._save_ckpt(step)
        self._write_speed(step - start)
        raise Paused(self.stage, step, self.steps)

    def _write_speed(self, steps: int) -> None:
        """STAGE/speed.json: the steps this process trained and their seconds (the step
        loop alone: no start-up, no region extraction), for planning a run's steps by
        the machine's measured speed (tools/make_sample_model.py)."""
        if self.dist.main and steps > 0:
            s = time.monotonic() - self._loop_t0
            os.makedirs(self.stage_dir, exist_ok=True)
            with open(os.path.join(self.stage_dir, "speed.json"), "w", encoding="utf-8") as f:
                json.dump({"steps": int(steps), "seconds": round(s, 3),
                           "steps_per_s": round(steps / max(s, 1e-9), 4)}, f)

    def _log_start(self, start: int) -> None:
        n = sum(p.numel() for p in self.opt.param_groups[0]["params"])
        _log(f"train {self.stage}: steps {start + 1}..{self.steps}, batch {self.batch} x "
             f"{self.dist.world} rank(s), lr {self.lr:g}, {n / 1e6:.2f} M parameters, "
             f"device {self.dist.device}, {len(self.ds)} training clips, precision "
             f"{self._precision_name()}")

    def _progress_printer(self):
        """progress(step, steps, loss) for the stages that run their own loop (fgd, pose):
        a line at the first and last step and every log_every seconds."""
        t0 = time.monotonic()
        last = [t0]

        def progress(step, steps, loss):
            now = time.monotonic()
            if now - last[0] >= self.log_every or step == steps or step == 1:
                last[0] = now
                ips = step / max(now - t0, 1e-9)
                _log(f"train {self.stage}: step {step}/{steps} loss {loss:.5g} {ips:.2f} it/s "
                     f"ETA {_fmt_time((steps - step) / max(ips, 1e-9))}")
        return progress

    def _precision_name(self) -> str:
        ctx = train_autocast(self.stage, self.dist.device, self.precision)
        return "fp32" if not isinstance(ctx, torch.autocast) else f"{ctx.fast_dtype} autocast, fp32 weights"

    def _log_step(self, done: int, start: int, t0: float, lv: float, parts: dict) -> None:
        ips = (done - start) / max(time.monotonic() - t0, 1e-9)
        eta = (self.steps - done) / max(ips, 1e-9)
        ptxt = " ".join(f"{k} {float(v):.4g}" for k, v in parts.items())
        extra = ""
        if self.last_reset is not None:
            extra = f" (last dead-code reset {self.last_reset[0]}+{self.last_reset[1]})"
        _log(f"train {self.stage}: step {done}/{self.steps} loss {lv:.5g} ({ptxt}) "
             f"{ips:.2f} it/s ETA {_fmt_time(eta)}{extra}")

    def _loop(self, start: int) -> dict:
        self.last_loss = float("nan")
        self.last_reset = None
        if start >= self.steps:
            if self.dist.main:
                _log(f"train {self.stage}: already at step {start} of {self.steps}")
            return {"steps": start, "resumed_at": start}
        if self.dist.main:
            self._log_start(start)
        with _Prefetch(self._step_inputs, start, self.steps, self.PREFETCH) as inputs:
            return self._steps(start, inputs)

    def _step_inputs(self, step: int):
        """The seed, generators and batch of `step`: a function of the step alone."""
        s = step_seed(self.seed, self.stage, step, self.dist.rank)
        rng = np.random.default_rng(s)
        gen = torch.Generator().manual_seed(s)
        return s, rng, gen, self.make_batch(step, rng, gen)

    def _forward(self, batch, seed: int):
        """The loss of a step.  A compiled net that fails (no compiler, an unsupported op:
        torch.compile compiles at its first calls) is dropped for the eager one with one
        line, and the step runs again from its seed."""
        while True:
            try:
                with train_autocast(self.stage, self.dist.device, self.precision):
                    return self.net(*batch)
            except Exception as e:        # noqa: BLE001 - any compiler failure falls back
                if self.net is self.eager:
                    raise
                _log(f"train {self.stage}: torch.compile failed ({type(e).__name__}: "
                     f"{str(e).splitlines()[0][:160] if str(e) else ''}); training without it")
                self.net = self.eager
                self.opt.zero_grad(set_to_none=True)
                torch.manual_seed(seed)

    def _steps(self, start: int, inputs) -> dict:
        t0 = last_log = self._loop_t0 = time.monotonic()
        history, parts_history = [], []
        for step in range(start, self.steps):
            if (self.cancel is not None and self.cancel.is_set()) or (
                    self.stop_after and step >= self.stop_after):
                self._pause(step, start)
            s, rng, gen, batch = inputs(step)
            torch.manual_seed(s)
            for g in self.opt.param_groups:
                g["lr"] = self.lr * self.lr_factor(step)
            loss, parts = self._forward(batch, s)
            self.opt.zero_grad(set_to_none=True)
            self.scaler.scale(loss).backward()
            self.optimizer_step(step)
            self.after_step(step, batch, gen)
            lv = float(loss.detach())
            if not math.isfinite(lv):
                raise RuntimeError(f"train {self.stage}: the loss is {lv} at step {step + 1}; "
                                   "lower --lr or check the data")
            self.last_loss = lv
            history.append(lv)
            parts_history.append({k: float(v) for k, v in parts.items()})
            done = step + 1
            if done % self.ckpt_every == 0 or done == self.steps:
                self._save_ckpt(done)
            now = time.monotonic()
            if self.dist.main and (now - last_log >= self.log_every or done == self.steps
                                   or done == start + 1):
                last_log = now
                self._log_step(done, start, t0, lv, parts)
            if self.on_step is not None:
                self.on_step(done, self.steps, lv, now - t0, done - start)
        self._write_speed(self.steps - start)
        return {"steps": self.steps, "resumed_at": start, "history": history,
                "parts": parts_history, "seconds": time.monotonic() - t0}


#: stage-1 terms beside the part prior that a motion stage file's header records
#: (`motion_terms`, the train option's name with _ for -), those of them not 0
MOTION_TERMS = ("occlusion_target", "occlusion_tolerance", "warp_l1", "color_jitter", "hand_l1")
#: the part prior's terms: key in the header's `part_prior`, train option
PRIOR_TERMS = (("heatmap", "part_heatmap"), ("mask", "part_mask"))


def objective_header(opts: dict) -> dict:
    """The header entries (as dicts) of a motion stage trained with the stage-1 options
    `opts` (train's option names with _ for -; absent is 0): `part_prior` when its weight
    is above 0, `motion_terms` when one of MOTION_TERMS is.  objective_of_header inverts it."""
    out = {}
    terms = {k: opts[k] for k in MOTION_TERMS if opts.get(k, 0) > 0}
    if terms:
        out["motion_terms"] = terms
    if opts.get("part_prior", 0) > 0:
        prior = {"weight": float(opts["part_prior"]), "steps": int(opts.get("part_prior_steps", 0))}
        prior.update({key: opts[opt] for key, opt in PRIOR_TERMS if opts.get(opt, 0) > 0})
        out["part_prior"] = prior
    return out


def objective_of_header(entries: dict) -> dict:
    """checkpoint.header_objective's entries -> the stage-1 train options that continue
    them: {} without a part prior's weight; entries that are not positive numbers, and
    terms train does not know, left out."""
    def positive(v):
        return isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0
    prior, terms = entries.get("part_prior", {}), entries.get("motion_terms", {})
    if not positive(prior.get("weight")):
        return {}
    opts = {"part_prior": float(prior["weight"])}
    opts.update({opt: float(prior[key]) for key, opt in PRIOR_TERMS if positive(prior.get(key))})
    opts.update({k: terms[k] for k in MOTION_TERMS if positive(terms.get(k))})
    return opts


class MotionRun(StageRun):
    """Stage 1: MRAA self-reconstruction of frame pairs (docs/ARCHITECTURE.md, Training)."""

    stage = "motion"
    PREFETCH = True
    RESUME_KEYS = StageRun.RESUME_KEYS + ("part_prior", "part_prior_steps", "part_heatmap",
                                          "part_mask", "occlusion_target", "warp_l1",
                                          "occlusion_tolerance", "color_jitter", "video_weights",
                                          "hand_l1", "freeze_regions")

    def __init__(self, *args, part_prior: float = 0.0, part_prior_steps: int = 0,
                 part_heatmap: float = 0.0, part_mask: float = 0.0, occlusion_target: float = 0.0,
                 warp_l1: float = 0.0, occlusion_tolerance: int = 0, color_jitter: float = 0.0,
                 video_weights=(), hand_l1: float = 0.0, freeze_regions: bool = False, **kw):
        """`part_prior`: weight of the part prior's L1 on region means (parts.py; 0:
        unsupervised regions, as MRAA); `part_heatmap`: weight of its heatmap term (needs
        `part_prior` > 0), `part_mask` that of its term on the flow's masks (likewise);
        `part_prior_steps`: the first steps they act on (0: every step);
        `occlusion_target`: weight of occlusion_target_loss (0: MRAA's unsupervised map);
        `warp_l1`: weight of warp_l1 (0: off); `occlusion_tolerance`: the
        occlusion target's tolerance, in map pixels (0: the pixel itself); `color_jitter`:
        the strength of augment.jitter_colors on each frame pair (0: none; MRAA 0.1);
        `video_weights`: `--video-weight` strings PATTERN=W: clips of the matching
        videos are drawn W times as often (ClipDataset.weigh_videos); `hand_l1`: weight of
        parts.hand_l1 (needs 2D joints; 0: off); `freeze_regions`: the region predictor
        is not trained, so the regions, and the codebook and GPT learned on them, stay
        valid while the flow and the generator learn."""
        # the options are checked before the run opens its data
        if min(part_prior, part_prior_steps, part_heatmap, part_mask, occlusion_target, warp_l1,
               occlusion_tolerance, color_jitter, hand_l1) < 0:
            raise AngieInputError("--part-prior, --part-heatmap, --part-mask, --part-prior-steps, "
                                  "--occlusion-target, --occlusion-tolerance, --warp-l1, "
                                  "--color-jitter and --hand-l1 must not be negative")
        if color_jitter >= 1:
            raise AngieInputError(f"--color-jitter {color_jitter}: the strength is a fraction "
                                  "below 1 (MRAA trains with 0.1)")
        if occlusion_tolerance > 0 and occlusion_target <= 0:
            raise AngieInputError("--occlusion-tolerance is a setting of the occlusion target; give "
                                  "--occlusion-target a weight too (e.g. --occlusion-target 1)")
        for name, w in (("--part-heatmap", part_heatmap), ("--part-mask", part_mask)):
            if w > 0 and part_prior <= 0:
                raise AngieInputError(f"{name} is a term of the part prior; give --part-prior "
                                      "a weight too (e.g. --part-prior 10)")
        if freeze_regions and not kw.get("init_model"):
            raise AngieInputError("--freeze-regions keeps the regions of a trained model; give it "
                                  "--init-from MODEL (e.g. samples/models/angie-small.safetensors)")
        from .data import parse_video_weights
        self.video_weights = parse_video_weights(video_weights)
        super().__init__(*args, **kw)
        if self.video_weights:
            self.opts["video_weights"] = [list(w) for w in self.video_weights]
        self.part_prior, self.part_prior_steps = float(part_prior), int(part_prior_steps)
        self.part_heatmap, self.part_mask = float(part_heatmap), float(part_mask)
        self.opts["part_prior"] = self.part_prior
        self.opts["part_prior_steps"] = self.part_prior_steps
        self.occlusion_target, self.warp_l1 = float(occlusion_target), float(warp_l1)
        self.occlusion_tolerance = int(occlusion_tolerance)
        self.color_jitter = float(color_jitter)
        self.hand_l1, self.freeze_regions = float(hand_l1), bool(freeze_regions)
        # absent at 0: older ckpts resume
        for k in ("part_heatmap", "part_mask", "occlusion_target", "warp_l1", "occlusion_tolerance",
                  "color_jitter", "hand_l1", "freeze_regions"):
            if getattr(self, k) > 0:
                self.opts[k] = getattr(self, k)
        self.part_matrix = self.segments = self.hands = None

    @classmethod
    def options_from_args(cls, a) -> dict:
        return {"part_prior": a.part_prior, "part_prior_steps": a.part_prior_steps,
                "part_heatmap": a.part_heatmap, "part_mask": a.part_mask,
                "occlusion_target": a.occlusion_target, "warp_l1": a.warp_l1,
                "occlusion_tolerance": a.occlusion_tolerance, "color_jitter": a.color_jitter,
                "video_weights": a.video_weight or (), "hand_l1": a.hand_l1,
                "freeze_regions": a.freeze_regions}

    @staticmethod
    def default_lr(cfg: ModelConfig) -> float:
        return 2e-4

    def header_extra(self) -> dict:
        # the assembled model keeps these (assemble): the add-on names the regions, and a
        # fine-tune (train-speaker --part-prior auto) continues the same stage-1 objective
        keys = ("part_prior", "part_prior_steps") + tuple(o for _, o in PRIOR_TERMS) + MOTION_TERMS
        out = {k: json.dumps(v) for k, v in objective_header({k: getattr(self, k) for k in keys}).items()}
        if self.part_prior > 0:
            from .parts import region_parts
            out["region_parts"] = json.dumps(region_parts(self.cfg.num_regions))
        return out

    def _prior_on(self, step: int) -> bool:
        return self.part_prior > 0 and (self.part_prior_steps == 0 or step < self.part_prior_steps)

    def lr_factor(self, step: int) -> float:
        # MRAA's milestones (60 and 90 of 100 epochs)
        return 0.1 ** sum(step >= int(m * self.steps) for m in (0.6, 0.9))

    def _dataset(self):
        ds = super()._dataset()
        weighted = ds.weigh_videos(self.video_weights)
        if weighted and self.dist.main:
            _log(f"train motion: {len(weighted)} of {len(ds.videos)} training videos drawn with "
                 "weights " + ", ".join(sorted({f'{w:g}' for w in weighted.values()})))
        return ds

    def setup(self, model):
        vgg = VGG19Features.from_file(self.vgg19).to(self.dist.device) if self.vgg19 else None
        if self.part_prior > 0 or self.hand_l1 > 0:
            from .parts import hand_matrix, part_matrix, segment_matrix
            flag = "--part-prior" if self.part_prior > 0 else "--hand-l1"
            names = None
            for vi in range(len(self.ds.videos)):
                if self.ds.joints(vi) is None:
                    raise AngieInputError(
                        f"{flag} needs the 2D joints of every training video; "
                        f"'{self.ds.video_dir(vi)}' has none (synthetic footage carries them; "
                        "`prepare --pose` adds them to real footage); "
                        f"train without {flag}")
                vn = self.ds.joint_names(vi)
                if names is not None and vn != names:
                    raise AngieInputError(f"the training videos name their joints differently "
                                          f"('{self.ds.video_dir(vi)}'); prepare them again")
                names = vn
            if self.part_prior > 0:
                self.part_matrix = part_matrix(names, self.cfg.num_regions)
                self.segments = segment_matrix(names, self.cfg.num_regions)
            if self.hand_l1 > 0:
                self.hands = hand_matrix(names)
        module = MotionStage(model, vgg, self.part_prior, self.part_heatmap, self.part_mask,
                             self.occlusion_target, self.warp_l1, self.occlusion_tolerance,
                             self.hand_l1, self.freeze_regions)
        params = [p for n, p in module.named_parameters()
                  if not n.startswith("vgg.") and p.requires_grad]
        return module, torch.optim.Adam(params, lr=self.lr, betas=(0.5, 0.999))

    def make_batch(self, step, rng, gen):
        from .data import frames_to_tensor
        dev = self.dist.device
        prior = self._prior_on(step)
        got = self.ds.frame_pairs(rng, self.batch, with_joints=prior or self.hand_l1 > 0)
        tps = RandomTPS(self.batch, dev, gen, **TPS)
        from .augment import jitter_colors
        pair = jitter_colors((frames_to_tensor(got[0], dev), frames_to_tensor(got[1], dev)),
                             self.color_jitter, gen)
        batch = (*pair, tps)
        if prior:
            from .parts import part_points, part_targets
            parts = tuple(part_targets(j, self.part_matrix, dev) for j in got[2:])
            if self.part_heatmap > 0 or self.part_mask > 0:
                parts += tuple(part_points(j, self.segments, dev) for j in got[2:])
            batch += (parts,)
        if self.hand_l1 > 0:
            from .parts import hand_bones
            batch = batch + (() if prior else (None,)) + (tuple(hand_bones(j, self.hands, dev)
                                                                for j in got[2:]),)
        return batch


class _OnMotionRun(StageRun):
    """Stages that learn from the frozen stage-1 regions of the training videos (cached)."""

    def _motion(self, model) -> dict:
        self.motion = motion_cache(model, self.ds, self.run, self.dist, self._cache_key(model))
        return self.motion

    def _cache_key(self, model) -> str:
        return hashlib.sha256((_tensor_digest(model.stage_state(["motion"])) + _dataset_digest(self.ds))
                              .encode()).hexdigest()[:32]

    def _clip_starts(self, rng: np.random.Generator, n: int):
        """n (video index, start) pairs: a random clip plus a random offset below the stride."""
        ds = self.ds
        ci = rng.integers(0, len(ds.clips), size=n)
        off = rng.integers(0, ds.stride, size=n)
        out = []
        for c, o in zip(ci, off):
            vi, s = ds.clips[int(c)]
            s = min(s + int(o), ds.videos[vi]["n_frames"] - ds.T)
            out.append((vi, s))
        return out

    def _motion_batch(self, picks):
        T = self.ds.T
        mu = np.stack([self.motion[self.ds.videos[vi]["id"]][0][s:s + T] for vi, s in picks])
        Lp = np.stack([self.motion[self.ds.videos[vi]["id"]][1][s:s + T] for vi, s in picks])
        dev = self.dist.device
        return torch.from_numpy(mu).to(dev), torch.from_numpy(Lp).to(dev)


class VQRun(_OnMotionRun):
    """Stage 2a: the VQ-Motion Extractor on d_mu, d_L of the cached regions."""

    stage = "vq"
    RESUME_KEYS = StageRun.RESUME_KEYS + ("vq_reset_every", "vq_traj_weight")

    def __init__(self, *args, vq_reset_every: int = VQ_RESET_EVERY, vq_traj_weight: float = 0.0, **kw):
        super().__init__(*args, **kw)
        self.vq_reset_every = int(vq_reset_every)
        self.vq_traj_weight = float(vq_traj_weight)
        self.opts["vq_reset_every"] = self.vq_reset_every
        self.opts["vq_traj_weight"] = self.vq_traj_weight

    @staticmethod
    def default_lr(cfg: ModelConfig) -> float:
        return 3e-5 if cfg.name == "paper" else 3e-4       # the paper's lr; small presets learn faster

    @classmethod
    def options_from_args(cls, a) -> dict:
        return {"vq_reset_every": a.vq_reset_every, "vq_traj_weight": a.vq_traj_weight}

    def setup(self, model):
        motion = self._motion(model)
        if not self.init_model:     # a fine-tuned codebook keeps the units it was learned in
            model.vq.set_normalisation(*delta_std(motion, self.ds))
        module = VQStage(model, self.vq_traj_weight)
        return module, torch.optim.Adam(list(module.parameters()), lr=self.lr)

    def make_batch(self, step, rng, gen):
        return vq_streams(*self._motion_batch(self._clip_starts(rng, self.batch)))

    def after_step(self, step, batch, gen) -> None:
        if (step + 1) % self.vq_reset_every == 0 and step + 1 < self.steps:
            d_mu, d_L = batch
            n_mu, n_L = self.model.vq.reset_dead_codes(d_mu, d_L, threshold=1.0, generator=gen)
            if self.dist.active:     # rank 0's reset wins
                vq = self.model.vq
                self.dist.broadcast_([vq.quant_mu.codebook, vq.quant_L.codebook,
                                      vq.quant_mu.usage, vq.quant_L.usage])
            self.last_reset = (n_mu, n_L)


class GPTRun(_OnMotionRun):
    """Stage 2b: the Co-Speech GPT on the frozen VQ's codes, and the motion refinement."""

    stage = "gpt"
    RESUME_KEYS = StageRun.RESUME_KEYS + ("refine",)

    def __init__(self, *args, refine_batch: int | None = None, refine_frames: int | None = None, **kw):
        super().__init__(*args, **kw)
        self.refine_batch = min(self.batch, int(refine_batch or self.batch))
        self.refine_frames = min(self.cfg.clip_frames, int(refine_frames or self.cfg.clip_frames))
        self.opts["refine"] = [self.refine_batch, self.refine_frames]

    @staticmethod
    def default_lr(cfg: ModelConfig) -> float:
        return 3e-4                                         # Bailando's GPT lr (the paper gives none)

    @classmethod
    def options_from_args(cls, a) -> dict:
        return {"refine_batch": a.refine_batch, "refine_frames": a.refine_frames}

    def setup(self, model):
        motion = self._motion(model)
        model.vq.eval()
        for p in model.vq.parameters():
            p.requires_grad_(False)
        if not self.init_model:
            # from scratch only: fine-tuned weights keep the units they were learned in
            # (measured again on new footage, the shipped model lost a third of its motion
            # in speech within 300 steps; kept, it did not: docs/MODEL_HISTORY.md)
            model.refine.set_normalisation(*self._refine_normalisation(model))
            model.gpt.set_normalisation(*ref_stats(motion, self.ds))
        module = GPTStage(model)
        return module, torch.optim.Adam(list(module.parameters()), lr=self.lr)

    @torch.no_grad()
    def _refine_normalisation(self, model):
        """MFCC mean and std per cepstrum over the training videos, and the per-channel
        std of the refinement targets over every training clip (the refiner's units)."""
        s1 = s2 = 0.0
        n = 0
        for vi in range(len(self.ds.videos)):
            mf = np.asarray(self.ds.arrays(vi)[1], np.float64).reshape(-1, self.cfg.audio.n_mfcc)
            s1, s2, n = s1 + mf.sum(0), s2 + (mf * mf).sum(0), n + len(mf)
        mean = s1 / n
        std = np.sqrt(np.maximum(s2 / n - mean * mean, 0.0))
        res = []
        clips = list(self.ds.clips)
        for a in range(0, len(clips), 64):
            mu, Lp = self._motion_batch(clips[a:a + 64])
            res.append(refine_target(model.vq, mu, Lp, model.cfg.refine.anchor_s)[2].flatten(0, 1).cpu())
        res_std = torch.cat(res).flatten(1).std(dim=0)
        return torch.from_numpy(mean).float(), torch.from_numpy(std).float(), res_std

    def make_batch(self, step, rng, gen):
        """Codes of the frozen VQ, onset pooled to codes, the reference condition, MFCC
        and the refinement target of a batch of clips."""
        from ..audio import pool_to_codes
        dev = self.dist.device
        picks = self._clip_starts(rng, self.batch)
        mu, Lp = self._motion_batch(picks)
        T = self.ds.T
        codes_mu, codes_L, residual = refine_target(self.model.vq, mu, Lp, self.model.cfg.refine.anchor_s)
        # the refiner sees the first refine_batch clips, each on a random window of
        # refine_frames frames (its BiLSTM runs over any length; this bounds the cost)
        nb, nf = self.refine_batch, self.refine_frames
        w0 = rng.integers(0, T - nf + 1, size=nb)
        onset, mfcc = [], []
        for j, (vi, s) in enumerate(picks):
            _, mf, on = self.ds.arrays(vi)
            onset.append(pool_to_codes(np.asarray(on[s:s + T]), self.cfg.vq.downsample))
            if j < nb:
                a = s + int(w0[j])
                mfcc.append(np.asarray(mf[a:a + nf]))
        residual = torch.stack([residual[j, int(w0[j]):int(w0[j]) + nf] for j in range(nb)])
        onset = torch.from_numpy(np.stack(onset)).to(dev)
        mfcc = torch.from_numpy(np.stack(mfcc)).to(dev)
        ref = torch.cat([mu[:, 0], Lp[:, 0]], dim=-1)        # (B, K, 5) the clips' first frames
        return (codes_mu, codes_L, onset, ref, mfcc, residual)


def _lab_module(name: str, what: str, fix: str):
    """core.lab.<name>, or the one-line refusal of a stage the extension zip cannot run
    (it ships training, not the lab's evaluation networks)."""
    import importlib
    lab = __package__.rsplit(".", 1)[0] + ".lab"
    try:
        return importlib.import_module(f"{lab}.{name}")
    except ModuleNotFoundError as e:
        if e.name not in (lab, f"{lab}.{name}"):
            raise
        raise AngieInputError(f"{what}, which belongs to the lab the extension does not ship; "
                              f"{fix}") from None


class FGDRun(_OnMotionRun):
    """The motion autoencoder of the FGD / Diversity metrics, on the cached trajectories."""

    stage = "fgd"

    def execute(self) -> dict:
        from .data import ClipDataset
        train_motion_ae = _lab_module("metrics", "the fgd stage trains the evaluation's feature "
                                      "autoencoder", "train with --no-fgd, or from a source "
                                      "checkout of the project").train_motion_ae
        self.ds = ClipDataset(self.data, "train", self.cfg)
        model = self.build_model()
        self.model = model
        motion = self._motion(model)
        if self.dist.main:
            motions = [np.concatenate([mu, Lp], axis=-1) for mu, Lp in
                       (motion[v["id"]] for v in self.ds.videos)]
            progress = self._progress_printer()
            ae = train_motion_ae(motions, self.cfg, steps=self.steps, seed=self.seed,
                                 progress=progress, batch_size=self.batch, lr=self.lr,
                                 device=self.dist.device)
            from ..checkpoint import save_checkpoint
            save_checkpoint(self.final_path, self.cfg, ae.state_for_file(), ["fgd"],
                            {"trained_steps": str(self.steps), "seed": str(self.seed),
                             "final_loss": f"{ae.loss_history[-1]:.6g}",
                             "inputs": json.dumps(self.opts.get("inputs", {}), sort_keys=True)})
            _log(f"train fgd: wrote {self.final_path}")
        self.dist.barrier()
        return {"steps": self.steps}


class PoseRun(StageRun):
    """The evaluation's pose extractor (core/lab/pose.py) on the frames and 2D joints of
    the training videos; RUN/pose.safetensors, beside the model.  Not part of --all."""

    stage = "pose"

    @staticmethod
    def default_lr(cfg: ModelConfig) -> float:
        return 2e-3

    def execute(self) -> dict:
        from .data import ClipDataset
        P = _lab_module("pose", "the pose stage trains the evaluation's pose extractor",
                        "train it from a source checkout of the project")
        ds = ClipDataset(self.data, "train")
        got = P.dataset_joints(ds)
        if not got:
            raise AngieInputError(f"dataset '{self.data}' has no training video with 2D joints; "
                                  "prepare synthetic footage (python -m core synth) for the pose "
                                  "extractor")
        names = ds.joint_names(got[0][0])
        if self.dist.main:
            progress = self._progress_printer()
            _log(f"train pose: {len(got)} videos, {sum(len(f) for _, f, _ in got)} frames, "
                 f"{len(names)} joints, steps {self.steps}, batch {self.batch}, lr {self.lr:g}")
            net = P.train_pose([f for _, f, _ in got], [j for _, _, j in got], names, self.steps,
                               self.seed, self.batch, self.lr, progress, self.dist.device)
            test = P.dataset_error(net.cpu(), ClipDataset(self.data, "test"))
            if test["error"] is not None:
                _log(f"train pose: mean joint error on the {test['frames']} test frames "
                     f"{test['error']:.4f} of the side (mean pose {test['mean_pose_error']:.4f})")
            P.save_pose(self.final_path, net, self.cfg,
                        {"trained_steps": str(self.steps), "seed": str(self.seed),
                         "final_loss": f"{net.loss_history[-1]:.6g}",
                         "test_error": "" if test["error"] is None else f"{test['error']:.6g}"})
            _log(f"train pose: wrote {self.final_path}")
        self.dist.barrier()
        return {"steps": self.steps}


RUNS = {r.stage: r for r in (MotionRun, VQRun, GPTRun, FGDRun, PoseRun)}


def default_lr(stage: str, cfg: ModelConfig) -> float:
    return RUNS[stage].default_lr(cfg)


def stage_run(stage: str, *args, **kw) -> StageRun:
    """The run of `stage` (motion, vq, gpt, fgd) with StageRun's arguments."""
    if stage not in RUNS:
        raise AngieInputError(f"unknown stage '{stage}'; stages: {', '.join(RUNS)}")
    return RUNS[stage](*args, **kw)


# ============================================================================ assembly

#: header keys of the motion stage file that the assembled model keeps
MOTION_HEADER_KEYS = ("part_prior", "motion_terms", "region_parts")


def assemble(run: str, out_path: str, include_fgd: bool = True, extra: dict | None = None) -> list:
    """RUN/motion, vq, gpt (+ fgd) .safetensors -> one model file; returns its stages."""
    from ..checkpoint import load_checkpoint, save_checkpoint
    from ..models import angie as A
    model = None
    for st in A.ALL_STAGES:
        path = os.path.join(run, f"{st}.safetensors")
        m = A.load_model(path, stages_required=[st])
        if model is None:
            model = m
        else:
            if m.cfg.to_json() != model.cfg.to_json():
                raise AngieInputError(f"'{path}' was trained with another config; retrain it")
            model.load_state_dict(m.stage_state([st]), strict=False)
    stages = list(A.ALL_STAGES)
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.stage_state(stages).items()}
    fgd_path = os.path.join(run, "fgd.safetensors")
    from ..checkpoint import read_header
    motion_meta = read_header(os.path.join(run, "motion.safetensors"))[0]
    extra = {**{k: motion_meta[k] for k in MOTION_HEADER_KEYS if k in motion_meta}, **(extra or {})}
    if include_fgd and os.path.exists(fgd_path):
        _, ft, _ = load_checkpoint(fgd_path, stages_required=["fgd"])
        tensors.update(ft)
        stages.append("fgd")
    save_checkpoint(out_path, model.cfg, tensors, stages, extra)
    A.load_model(out_path, stages_required=list(A.ALL_STAGES))     # it must load
    return stages


# ============================================================================ command line

def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m core train",
                                description="Train one ANGIE stage, or all of them (--all); "
                                            "see core/lab/train.py for losses and options.")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--stage", choices=STAGE_ORDER)
    g.add_argument("--all", action="store_true", help="motion, vq, gpt, fgd in order, then "
                   "RUN/model.safetensors")
    p.add_argument("--config", default="tiny", help="preset (tiny, small, paper) or config JSON (default tiny)")
    p.add_argument("--data", required=True, help="dataset folder written by `python -m core prepare`")
    p.add_argument("--out", required=True, help="run folder (checkpoints, stage files, model)")
    p.add_argument("--steps", type=int, default=None, help="total steps of the stage")
    p.add_argument("--batch", type=int, default=None, help="clips (or frame pairs) per step and rank")
    p.add_argument("--lr", type=float, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    p.add_argument("--vgg19", default=None, help="VGG19 weights (safetensors, torchvision layout) "
                   "for MRAA's perceptual loss; default: the download-free fallback")
    p.add_argument("--ckpt-every", type=int, default=500, help="checkpoint interval in steps (default 500)")
    p.add_argument("--stop-after", type=int, default=0, metavar="K",
                   help="with --stage motion, vq or gpt: stop after step K with a checkpoint, the "
                        "learning-rate schedule staying that of the stage's --steps (a probe of the "
                        "machine's speed: STAGE/speed.json); the command without it goes on exactly")
    p.add_argument("--from", dest="stages_from", default=None,
                   help="model file holding the earlier stages (default RUN/<stage>.safetensors)")
    p.add_argument("--init-from", dest="init_model", default=None, metavar="MODEL",
                   help="fine-tune: every stage trained starts from MODEL's weights of that stage "
                        "(a model file of the same config, e.g. RUN/model.safetensors of another run)")
    p.add_argument("--log-every", type=float, default=10.0, help="seconds between progress lines")
    for s in STAGE_ORDER:
        p.add_argument(f"--steps-{s}", type=int, default=None)
        p.add_argument(f"--batch-{s}", type=int, default=None)
        p.add_argument(f"--lr-{s}", type=float, default=None)
    p.add_argument("--no-fgd", action="store_true", help="--all without the fgd autoencoder")
    p.add_argument("--refine-batch", type=int, default=None,
                   help="gpt stage: clips of each batch the refiner trains on (default: all)")
    p.add_argument("--refine-frames", type=int, default=None,
                   help="gpt stage: frames of the random window the refiner sees per clip "
                        "(default: the whole clip)")
    p.add_argument("--vq-reset-every", type=int, default=VQ_RESET_EVERY,
                   help=f"vq stage: steps between dead-code resets (default {VQ_RESET_EVERY})")
    p.add_argument("--vq-traj-weight", type=float, default=0.0,
                   help="vq stage: weight of an extra L1 on the cumulative sums (trajectories) "
                        "of the decoded deltas (default 0: the paper's loss only)")
    p.add_argument("--part-prior", type=float, default=0.0, metavar="WEIGHT",
                   help="motion stage: weight of the part prior, an L1 tying region k to body part k "
                        "(core/training/parts.py; needs footage with 2D joints: synthetic, or prepared "
                        "with --pose); "
                        "default 0: unsupervised regions as in MRAA")
    p.add_argument("--part-prior-steps", type=int, default=0, metavar="N",
                   help="motion stage: the part prior acts on the first N steps only (default 0: all)")
    p.add_argument("--part-heatmap", type=float, default=0.0, metavar="WEIGHT",
                   help="motion stage: weight of the part prior's heatmap term, a KL pulling region "
                        "k's heatmap to Gaussians along part k's bone (with --part-prior; "
                        "default 0: the L1 on the means only)")
    p.add_argument("--part-mask", type=float, default=0.0, metavar="WEIGHT",
                   help="motion stage: weight of the part prior's mask term, a cross-entropy giving "
                        "the pixels near part k's bone to region k's motion in the flow's masks "
                        "(with --part-prior; default 0: off)")
    p.add_argument("--occlusion-target", type=float, default=0.0, metavar="WEIGHT",
                   help="motion stage: weight of a cross-entropy teaching the occlusion map where the "
                        "warped source disagrees with the driving frame, for the generator to fill "
                        "(any footage; default 0: MRAA's unsupervised map, which saturated at 1)")
    p.add_argument("--occlusion-tolerance", type=int, default=0, metavar="PIXELS",
                   help="motion stage: with --occlusion-target, the warped source counts as showing a "
                        "driving pixel when it does so within this many pixels of the occlusion map "
                        "(a part carried slightly short stays warped, not repainted; default 0)")
    p.add_argument("--color-jitter", type=float, default=0.0, metavar="STRENGTH",
                   help="motion stage: jitter brightness, contrast, saturation and hue of each frame "
                        "pair by up to this fraction (MRAA's augmentation: 0.1; default 0: none)")
    p.add_argument("--video-weight", action="append", default=None, metavar="PATTERN=W",
                   help="motion stage: draw the frame pairs of the training videos whose id, speaker "
                        "or look matches PATTERN (wildcards allowed) W times as often; repeatable, "
                        "the weights of every matching pattern multiply (default: all alike)")
    p.add_argument("--warp-l1", type=float, default=0.0, metavar="WEIGHT",
                   help="motion stage: weight of an L1 between the source warped by the flow and the "
                        "driving frame (the flow learns where the occlusion map hides it; default 0)")
    p.add_argument("--hand-l1", type=float, default=0.0, metavar="WEIGHT",
                   help="motion stage: weight of an L1 on the pixels near the hands in the source and "
                        "the driving frame (needs 2D joints; default 0: off)")
    p.add_argument("--freeze-regions", action="store_true",
                   help="motion stage: keep the region predictor of --init-from as it is and train the "
                        "flow and the generator only (the regions, and a codebook and GPT learned on "
                        "them, stay valid)")
    p.add_argument("--precision", choices=("auto", "fp32", "bf16", "fp16"), default="auto",
                   help="motion stage: bf16 = bf16 autocast, weights stay fp32; auto = bf16 on a GPU "
                        "and on a CPU with bf16 arithmetic (AMX, AVX512-BF16), else fp32")
    p.add_argument("--compile", action="store_true",
                   help="motion stage: through torch.compile (eager if it fails); off by default: "
                        "on the 2-core CPU it had not compiled the step after 10 minutes")
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads (default: torch's choice; 1 is fastest on a busy machine)")
    return p


def _stage_opts(a, stage: str, cfg: ModelConfig):
    # --steps-STAGE (etc.) over --steps over the default, with --all and with --stage alike
    steps = getattr(a, f"steps_{stage}")
    steps = steps if steps is not None else (a.steps if a.steps is not None else DEFAULT_STEPS[stage])
    batch = getattr(a, f"batch_{stage}")
    batch = batch if batch is not None else (a.batch if a.batch is not None else DEFAULT_BATCH[stage])
    lr = getattr(a, f"lr_{stage}")
    lr = lr if lr is not None else (a.lr if a.lr is not None else default_lr(stage, cfg))
    if steps < 1 or batch < 1 or not lr > 0:
        raise AngieInputError(f"stage {stage}: steps, batch and lr must be positive")
    return steps, batch, lr


def run_stage(a, stage: str, cfg: ModelConfig, dist: Dist, **hooks) -> dict:
    """One stage as the command line `a` asks; `hooks`: StageRun's on_step and cancel."""
    steps, batch, lr = _stage_opts(a, stage, cfg)
    if a.ckpt_every < 1 or a.vq_reset_every < 1:
        raise AngieInputError("--ckpt-every and --vq-reset-every must be at least 1")
    if a.stop_after and stage in ("fgd", "pose"):
        raise AngieInputError(f"--stop-after: the {stage} stage has no resumable step loop; use it "
                              "with --stage motion, vq or gpt")
    r = stage_run(stage, cfg, a.data, a.out, steps, batch, lr, a.seed, dist, a.ckpt_every,
                  vgg19=a.vgg19, stages_from=a.stages_from, log_every=a.log_every,
                  precision=a.precision, init_model=a.init_model if stage != "fgd" else None,
                  compile=a.compile, stop_after=a.stop_after,
                  **hooks, **RUNS[stage].options_from_args(a))
    return r.execute()


def main(argv: list[str]) -> int:
    a = _parser().parse_args(argv)
    cfg = load_config(a.config)
    if a.threads is not None:
        if a.threads < 1:
            raise AngieInputError("--threads must be at least 1")
        torch.set_num_threads(a.threads)
    if a.stop_after and a.all:
        raise AngieInputError("--stop-after goes with --stage motion, vq or gpt, not --all")
    if a.init_model:
        # --all trains neither the pose extractor nor, from MODEL, the fgd autoencoder
        check_init_model(a.init_model, cfg, [s for s in (STAGE_ORDER if a.all else (a.stage,))
                                             if s not in ("fgd", "pose")])
        check_run_init(a.out, a.init_model)
    dist = Dist(a.device)
    try:
        if dist.main:
            os.makedirs(a.out, exist_ok=True)
        dist.barrier()
        if not a.all:
            t0 = time.monotonic()
            try:
                run_stage(a, a.stage, cfg, dist)
            except Paused as p:
                if not a.stop_after or p.step < a.stop_after:
                    raise
                if dist.main:
                    _log(f"train {a.stage}: stopped after step {p.step} of {p.steps} (--stop-after); "
                         "the same command without --stop-after goes on from there")
                return 0
            if dist.main:
                _log(f"train {a.stage}: done in {_fmt_time(time.monotonic() - t0)}")
            return 0
        stages = [s for s in STAGE_ORDER if s != "pose" and (s != "fgd" or not a.no_fgd)]
        times = {}
        for st in stages:
            t0 = time.monotonic()
            steps, _, _ = _stage_opts(a, st, cfg)
            final = os.path.join(a.out, f"{st}.safetensors")
            if _stage_done(final, steps, st, a.out, init_digest(a.init_model) if st != "fgd" else None):
                if dist.main:
                    _log(f"train {st}: {final} is already trained ({steps} steps); skipped")
                continue
            run_stage(a, st, cfg, dist)
            times[st] = time.monotonic() - t0
            if dist.main:
                _log(f"train {st}: done in {_fmt_time(times[st])}")
        if dist.main:
            out = os.path.join(a.out, "model.safetensors")
            got = assemble(a.out, out, include_fgd="fgd" in stages,
                           extra={"trained_by": "python -m core train --all",
                                  "steps": json.dumps({s: _stage_opts(a, s, cfg)[0] for s in stages}),
                                  "seed": str(a.seed),
                                  "init_from": os.path.basename(a.init_model) if a.init_model else ""})
            size = os.path.getsize(out) / 1e6
            _log(f"train: wrote {out} ({size:.1f} MB, stages {', '.join(got)})")
        dist.barrier()
        return 0
    finally:
        dist.close()


def file_digest(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for blk in iter(lambda: f.read(1 << 20), b""):
            h.update(blk)
    return h.hexdigest()[:32]


def _stage_done(final: str, steps: int, stage: str, run: str, init: str | None = None) -> bool:
    """RUN/<stage>.safetensors exists, was trained for `steps` steps, from the init model
    of digest `init` (None: from scratch) and from the stage files that are in RUN now (a
    retrained earlier stage makes it stale)."""
    if not os.path.exists(final):
        return False
    try:
        from ..checkpoint import read_header
        meta, _ = read_header(final)
        if int(meta.get("trained_steps", "-1")) != steps:
            return False
        if meta.get("init_model", "") != (init or ""):
            return False
        inputs = json.loads(meta.get("inputs", "{}"))
        for need in NEEDS[stage]:
            p = os.path.join(run, f"{need}.safetensors")
            if not os.path.exists(p) or inputs.get(need) != file_digest(p):
                return False
        return True
    except (AngieInputError, ValueError, OSError):
        return False


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main(sys.argv[1:]))


# ============================================================================ fine-tuning

def config_diff(a: dict, b: dict, prefix: str = "") -> list[str]:
    """The fields where two config dicts (ModelConfig.to_dict) differ, in field order:
    ["region.num_regions 10 vs 4", ...]."""
    out = []
    keys = list(a) + [k for k in b if k not in a]
    for k in sorted(keys, key=lambda k: k == "name"):      # a name says least: last
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += config_diff(va, vb, f"{prefix}{k}.")
        elif va != vb:
            show = (lambda v: json.dumps(list(v) if isinstance(v, tuple) else v))
            out.append(f"{prefix}{k} {show(va)} vs {show(vb)}")
    return out


def check_init_model(path: str, cfg: ModelConfig, stages) -> None:
    """--init-from MODEL: a readable model file of exactly the run's config that holds
    `stages`; otherwise the one-line refusal naming the first differing fields."""
    from ..checkpoint import peek
    mcfg, have = peek(path)
    if mcfg.to_json() != cfg.to_json():
        diff = config_diff(mcfg.to_dict(), cfg.to_dict())
        more = f" and {len(diff) - 3} more" if len(diff) > 3 else ""
        raise AngieInputError(f"--init-from '{path}' has another config than the run's "
                              f"'{cfg.name}' (model vs run: {', '.join(diff[:3])}{more}); fine-tune "
                              f"with the model's own config (--config '{mcfg.name}' or its JSON, "
                              "`python -m core info MODEL` shows it) or choose a model of this config")
    missing = [s for s in stages if s not in have]
    if missing:
        raise AngieInputError(f"--init-from '{path}' lacks the trained stage(s) {', '.join(missing)} "
                              f"(it has: {', '.join(have) or 'none'}); choose a complete model")


def init_digest(path: str | None) -> str | None:
    return file_digest(path) if path else None


def refuse_other_init(ckpt_path: str, stage_dir: str, old: dict, new: dict) -> None:
    """A stage checkpoint started from another init model (or from scratch, or the other
    way round) than this run: resuming would mix two runs."""
    if old.get("init_model") == new.get("init_model"):
        return

    def what(o):
        return (f"fine-tuned from '{o.get('init_name')}' ({o['init_model'][:12]})"
                if o.get("init_model") else "trained from scratch")
    raise AngieInputError(f"'{ckpt_path}' was {what(old)}, this run is {what(new)}; resume with "
                          f"the same --init-from, or delete '{stage_dir}' (or choose another run "
                          "folder) to start over")


def check_run_init(run: str, init_model: str | None) -> None:
    """Before any work: every stage checkpoint in RUN must come from the same init model
    as this run (refuse_other_init)."""
    new = {"init_model": init_digest(init_model),
           "init_name": os.path.basename(init_model) if init_model else None}
    for st in STAGE_ORDER:
        ck = os.path.join(run, st, "ckpt.safetensors")
        if not os.path.exists(ck):
            continue
        try:
            from ..checkpoint import read_header
            old = json.loads(read_header(ck)[0].get("options", "{}"))     # the header only
        except (AngieInputError, ValueError):
            continue                    # the stage itself says what is wrong with it
        refuse_other_init(ck, os.path.join(run, st), old, new)
