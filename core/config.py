"""Configuration of every ANGIE network: one dataclass per model, three presets.

`paper` holds every number the paper and its supplement give (256 x 256, 25 fps,
K = 20 regions, codebooks of M = 512 entries of dimension l = 512, clips of T = 96
frames, GPT 12 layers x 768 wide x 12 heads).  `tiny` (64 x 64) is small enough to train on a
2-core CPU and is the preset of the shipped sample model.  `small` (128 x 128) has the
widths chosen by measurement on such a CPU (README, "Performance": inference well above
real time, stage 1 fast enough for thousands of steps in a two-hour `make sample-model`).

No torch here: the Blender side reads configs too.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field

from .errors import AngieInputError
from .framerate import NATIVE_FPS


#: the MFCC variants of AudioConfig.mfcc (core.audio.mfcc)
MFCC_VARIANTS = ("librosa", "psf")

_LAYER_COUNTS = ("num_blocks", "num_down_blocks", "num_bottleneck_blocks", "n_layer", "lstm_layers")


@dataclass(frozen=True)
class AudioConfig:
    """Audio features (supplement G)."""
    sample_rate: int = 16000
    fps: int = NATIVE_FPS           # the model's native video rate (framerate.NATIVE_FPS)
    # MFCC: 25 ms window, 10 ms step, 13 cepstra (first dropped -> 12), 26 filters, FFT 512
    mfcc_win_ms: float = 25.0
    mfcc_step_ms: float = 10.0
    n_cepstra: int = 13
    n_filters: int = 26
    n_fft: int = 512
    mfcc_window: int = 28           # sliding window of MFCC frames per video frame
    # which MFCC (core.audio.mfcc): "librosa" (Hann window, power in dB, c1..c12), what
    # every model made before the variant existed was trained on, hence the default of a
    # config without the key; "psf", python_speech_features 0.6's `mfcc` whose defaults
    # are the supplement's numbers (pre-emphasis, rectangular window, natural log,
    # lifter 22, log energy as the first coefficient), for new models
    mfcc: str = "librosa"
    # onset features: librosa, hop 512, tempogram window 384, lag 1
    onset_hop: int = 512
    tempogram_win: int = 384
    onset_lag: int = 1
    n_chroma: int = 12
    n_tempo_bins: int = 28

    @property
    def n_mfcc(self) -> int:
        return self.n_cepstra - 1

    def feature_dict(self) -> dict:
        """The fields as a dict, without `mfcc` when it is the default "librosa": configs,
        model files and prepared datasets made before the variant existed carry no such
        key, and a model rebuilt with the old variant keeps a byte-identical header."""
        d = dict(self.__dict__)
        if d.get("mfcc") == "librosa":
            del d["mfcc"]
        return d

    @property
    def onset_dim(self) -> int:
        """chroma_cqt (12) + tempogram (384) + onset strength (1) + onset beat (1)
        + onset tempo (28 soft bins) = 426 in the paper preset."""
        return self.n_chroma + self.tempogram_win + 1 + 1 + self.n_tempo_bins


@dataclass(frozen=True)
class RegionPredictorConfig:
    """MRAA region predictor: U-Net (5 down, 5 up), 7x7 conv to K heatmaps."""
    num_regions: int = 20
    block_expansion: int = 32
    max_features: int = 1024
    num_blocks: int = 5
    scale_factor: float = 0.25      # input is downscaled (256 -> 64) with anti-aliasing
    temperature: float = 0.1        # softmax temperature over pixels


@dataclass(frozen=True)
class FlowConfig:
    """Pixel-wise flow predictor (same U-Net style); no background motion."""
    block_expansion: int = 64
    max_features: int = 1024
    num_blocks: int = 5
    scale_factor: float = 0.25      # flow at 1/4 resolution
    region_var: float = 0.01        # variance of the Gaussian used when covariances are off


@dataclass(frozen=True)
class GeneratorConfig:
    """Johnson-style generator: 7x7 conv, 2 down, 6 residual, 2 up, skips."""
    block_expansion: int = 64
    max_features: int = 512
    num_down_blocks: int = 2
    num_bottleneck_blocks: int = 6
    skips: bool = True


@dataclass(frozen=True)
class VQConfig:
    """VQ-Motion Extractor: per stream (d_mu, d_L) a conv1d encoder (3 x k3 s2 p1,
    downsampling 8), a codebook of M entries of dimension l, a decoder (3 x upsample 2
    + conv k3 s1 p1)."""
    codebook_size: int = 512        # M
    code_dim: int = 512             # l
    hidden: int = 512
    beta: float = 0.1               # commitment weight (beta1 = beta2)
    downsample: int = 8


@dataclass(frozen=True)
class GPTConfig:
    """Co-Speech GPT (cross-conditional, Bailando style)."""
    n_layer: int = 12
    n_embd: int = 768
    n_head: int = 12
    dropout: float = 0.1
    block_size: int = 12            # T' codes per clip (T = 96 / 8)


@dataclass(frozen=True)
class RefineConfig:
    """Motion refinement: Table 1 audio encoder (128-d per frame) + BiLSTM -> residuals."""
    conv_channels: tuple = (64, 128, 256, 256, 512)
    fc_dims: tuple = (2048, 256, 128)
    lstm_hidden: int = 128
    lstm_layers: int = 1
    # the drift anchor (s) of the motion pattern the refiner is trained against and
    # inference sums with: decoded deltas relax towards the reference pose with this time
    # constant (0: the paper's plain cumulative sum); README "Drift anchor" has the numbers
    anchor_s: float = 6.0


@dataclass(frozen=True)
class ModelConfig:
    name: str = "paper"
    image_size: int = 256
    clip_frames: int = 96           # T
    clip_stride: int = 32
    audio: AudioConfig = field(default_factory=AudioConfig)
    region: RegionPredictorConfig = field(default_factory=RegionPredictorConfig)
    flow: FlowConfig = field(default_factory=FlowConfig)
    generator: GeneratorConfig = field(default_factory=GeneratorConfig)
    vq: VQConfig = field(default_factory=VQConfig)
    gpt: GPTConfig = field(default_factory=GPTConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)

    @property
    def num_regions(self) -> int:
        return self.region.num_regions

    @property
    def codes_per_clip(self) -> int:
        return self.clip_frames // self.vq.downsample

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["audio"] = self.audio.feature_dict()
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        kw = {}
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise AngieInputError(f"config has unknown keys {sorted(unknown)}; "
                                  "use a config written by this version of the add-on")
        sub_types = {"audio": AudioConfig, "region": RegionPredictorConfig, "flow": FlowConfig,
                     "generator": GeneratorConfig, "vq": VQConfig, "gpt": GPTConfig,
                     "refine": RefineConfig}
        for k, v in d.items():
            if k in sub_types:
                t = sub_types[k]
                fnames = {f.name for f in dataclasses.fields(t)}
                bad = set(v) - fnames
                if bad:
                    raise AngieInputError(f"config section '{k}' has unknown keys {sorted(bad)}")
                v = {kk: (tuple(vv) if isinstance(vv, list) else vv) for kk, vv in v.items()}
                kw[k] = t(**v)
            else:
                kw[k] = v
        cfg = cls(**kw)
        cfg.validate()
        return cfg

    @classmethod
    def from_json(cls, s: str) -> "ModelConfig":
        return cls.from_dict(json.loads(s))

    def validate(self) -> None:
        # a model file's config drives work done before its tensors are checked (the audio
        # features run while the model loads): keep the audio numbers in a sane range
        a = self.audio
        if a.fps != NATIVE_FPS:
            raise AngieInputError(f"audio.fps {a.fps} is not the networks' native rate {NATIVE_FPS}")
        if not 8000 <= a.sample_rate <= 96000:
            raise AngieInputError(f"audio.sample_rate {a.sample_rate} is outside 8000..96000 Hz")
        for name in ("fps", "n_cepstra", "n_filters", "n_fft", "mfcc_window", "onset_hop",
                     "tempogram_win", "onset_lag", "n_chroma", "n_tempo_bins"):
            if not 1 <= getattr(a, name) <= 65536:
                raise AngieInputError(f"audio.{name} {getattr(a, name)} is outside 1..65536")
        if not (0 < a.mfcc_win_ms <= 1000 and 0 < a.mfcc_step_ms <= 1000):
            raise AngieInputError("audio.mfcc_win_ms and mfcc_step_ms must be in (0, 1000]")
        if a.mfcc not in MFCC_VARIANTS:
            raise AngieInputError(f"audio.mfcc '{a.mfcc}' is not one of {', '.join(MFCC_VARIANTS)}")
        if self.vq.downsample < 1 or self.clip_frames % self.vq.downsample:
            raise AngieInputError(f"clip_frames {self.clip_frames} must be a multiple of "
                                  f"the VQ downsampling {self.vq.downsample}")
        if self.gpt.n_head < 1 or self.gpt.n_embd % self.gpt.n_head:
            raise AngieInputError("gpt.n_embd must be divisible by gpt.n_head (at least 1)")
        # structure bounds: a crafted config is sized on the meta device before anything is
        # allocated, but a million layers would take long to build even there
        for section in (self.region, self.flow, self.generator, self.vq, self.gpt, self.refine):
            for f in dataclasses.fields(section):
                v = getattr(section, f.name)
                items = v if isinstance(v, tuple) else (v,)
                if isinstance(v, tuple) and len(v) > 16:
                    raise AngieInputError(f"{f.name} has {len(v)} entries, more than 16")
                for x in items:
                    if isinstance(x, int) and not isinstance(x, bool) and not 0 <= x <= 1 << 20:
                        raise AngieInputError(f"{f.name} {x} is outside 0..{1 << 20}")
            for name in _LAYER_COUNTS:
                n = getattr(section, name, 0)
                if isinstance(n, int) and n > 64:
                    raise AngieInputError(f"{name} {getattr(section, name)} is over 64 layers")
        if not 0.0 <= float(self.refine.anchor_s) <= 3600.0:
            raise AngieInputError(f"refine.anchor_s {self.refine.anchor_s} is outside 0..3600 s")
        if self.image_size < 4 or self.image_size % 4:
            raise AngieInputError("image_size must be a positive multiple of 4")


def paper() -> ModelConfig:
    # the supplement's MFCC is python_speech_features' (PAPER_FACTS, "MFCC as the
    # supplement describes it"); `tiny` keeps the variant the shipped model was trained on
    return ModelConfig(audio=AudioConfig(mfcc="psf"))


def tiny() -> ModelConfig:
    return ModelConfig(
        name="tiny",
        image_size=64,
        region=RegionPredictorConfig(num_regions=10, block_expansion=16, max_features=128,
                                     scale_factor=0.5),
        flow=FlowConfig(block_expansion=16, max_features=128, scale_factor=0.5),
        generator=GeneratorConfig(block_expansion=16, max_features=128),
        vq=VQConfig(codebook_size=128, code_dim=64, hidden=64),
        gpt=GPTConfig(n_layer=4, n_embd=128, n_head=4, dropout=0.1),
        refine=RefineConfig(conv_channels=(16, 32, 64, 64, 64), fc_dims=(256, 128, 128),
                            lstm_hidden=64),
    )


def small() -> ModelConfig:
    """128 x 128 px, 10 regions (MRAA's TED config), the supplement's MFCC ("psf") like
    `paper`.  Region and flow hourglasses see the frame at half size (64 x 64, the
    heatmap size of the paper at 256 px) with tiny's widths; the generator is 1.5x tiny's
    width (24 channels at 128 px, 48 at 64, 96 in the six bottleneck blocks at 32); VQ
    (256 codes of 128) and GPT (6 layers x 128) between tiny and paper.  6.0 M parameters
    with the FGD autoencoder: an fp32 model file of 24 MB, under samples/' 30 MB.  Chosen
    by measurement against tiny's generator width and twice it (README "Performance"):
    twice tiny's width cost 1.3x the stage-1 step time of this one."""
    return ModelConfig(
        name="small",
        image_size=128,
        audio=AudioConfig(mfcc="psf"),
        region=RegionPredictorConfig(num_regions=10, block_expansion=16, max_features=128,
                                     scale_factor=0.5),
        flow=FlowConfig(block_expansion=16, max_features=128, scale_factor=0.5),
        generator=GeneratorConfig(block_expansion=24, max_features=192),
        vq=VQConfig(codebook_size=256, code_dim=128, hidden=128),
        gpt=GPTConfig(n_layer=6, n_embd=128, n_head=4, dropout=0.1),
        refine=RefineConfig(conv_channels=(16, 32, 64, 64, 64), fc_dims=(256, 128, 128),
                            lstm_hidden=64),
    )


PRESETS = {"paper": paper, "small": small, "tiny": tiny}


def preset(name: str) -> ModelConfig:
    try:
        return PRESETS[name]()
    except KeyError:
        raise AngieInputError(f"unknown config preset '{name}'; choose one of "
                              f"{', '.join(PRESETS)}") from None


def load_config(name_or_path: str) -> ModelConfig:
    """A preset name or a JSON file written by ModelConfig.to_json."""
    if name_or_path in PRESETS:
        return preset(name_or_path)
    try:
        with open(name_or_path, encoding="utf-8") as f:
            return ModelConfig.from_json(f.read())
    except OSError as e:
        raise AngieInputError(f"config '{name_or_path}' is neither a preset "
                              f"({', '.join(PRESETS)}) nor a readable JSON file: {e.strerror}") from None
    except json.JSONDecodeError as e:
        raise AngieInputError(f"config file '{name_or_path}' is not valid JSON ({e.msg}, "
                              f"line {e.lineno})") from None
