"""Frozen configs of the policy: the model, its training, and the inference service.

Every field is a plain scalar, string or tuple so that a config travels inside a
checkpoint (``dataclasses.asdict``) and loads back with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Literal, get_args

from common.bounds import NonNegative, check_bounds
from common.bus import BusConfig
from common.errors import ConfigError

__all__ = ["ENCODERS", "PolicyConfig", "ServiceConfig", "TrainConfig", "from_dict"]

ENCODERS = ("cnn", "dinov2_vits14")
ActionFrame = Literal["keypoint", "pelvis"]
ACTION_FRAMES: tuple[str, ...] = get_args(ActionFrame)


@dataclass(frozen=True)
class PolicyConfig:
    """The diffusion policy's shape.

    Attributes:
        num_keypoints: 5 (K5, 47-D actions) or 7 (K7, 65-D).
        horizon: Action chunk length H (48 in the paper).
        q_low_history: Frames of the 15-D lower-body history (3 in the paper).
        q_low_min_span_rad: The q_low normalizer maps at least this span of each joint
            to [-1, 1] [rad]. The legs of a standing task vary by milliradians in the data
            (the IK's noise), and scaled to their own range a deviation of 0.01 rad at
            deployment (the deployment IK's, or the robot's) is an input of 5–100: far
            outside anything the network saw, it outweighs the images.
        step_dt_s: Time between two chunk steps and two history frames [s] (the
            keypoint rate is 1 / step_dt_s; 30 Hz, the wrist cameras' rate, by default).
        encoder: ``cnn`` (small, from scratch) or ``dinov2_vits14``.
        dinov2_weights: Local path of the official ``dinov2_vits14_pretrain.pth`` (None: random).
        freeze_encoder: Keep the image encoder's weights fixed while training.
        image_size: Side of the square wrist images [px].
        feature_dim: Width of the CNN image feature (DINOv2-S gives 384).
        cnn_channels: Channels of the CNN's stride-2 stages.
        down_dims: U-Net channels per level. Default 64, 128, 256: a chunk fits the
            executed horizon on a 2-core CPU (benchmarks/policy_latency.py); Diffusion
            Policy's 256, 512, 1024 is for a GPU host.
        step_embed_dim: Width of the diffusion-step embedding.
        kernel_size: U-Net temporal kernel; n_groups: GroupNorm groups.
        train_timesteps: DDPM steps (squared-cosine schedule).
        prediction_type: What the U-Net predicts: ``epsilon`` (the noise; Diffusion Policy's
            and UMI's default) or ``sample`` (the clean chunk; Diffusion Policy's other
            option, which learns a near-deterministic mapping in far fewer steps).
        inference_steps: DDIM steps at inference.
        action_frame: What an action step's keypoint poses are relative to
            (:mod:`services.policy.action`): ``keypoint``, each keypoint's own query-time
            pose (eq. rel_action, the paper's), or ``pelvis``, the query-time pelvis frame
            (the pelvis itself as with ``keypoint``).
    """

    num_keypoints: int = 5
    horizon: int = 48
    q_low_history: int = 3
    q_low_min_span_rad: float = 0.2
    step_dt_s: float = 1.0 / 30.0
    encoder: str = "cnn"
    dinov2_weights: str | None = None
    freeze_encoder: bool = False
    image_size: int = 224
    feature_dim: int = 128
    cnn_channels: tuple[int, ...] = (16, 32, 32, 64, 64)
    down_dims: tuple[int, ...] = (64, 128, 256)
    step_embed_dim: int = 128
    kernel_size: int = 5
    n_groups: int = 8
    train_timesteps: int = 100
    prediction_type: str = "epsilon"
    inference_steps: int = 8
    action_frame: ActionFrame = "keypoint"

    def __post_init__(self) -> None:
        if self.encoder not in ENCODERS:
            raise ConfigError(
                f"encoder {self.encoder!r} is unknown; valid encoders: {', '.join(ENCODERS)}"
            )
        if self.prediction_type not in ("epsilon", "sample"):
            raise ConfigError(
                f"prediction_type {self.prediction_type!r} is unknown; valid: epsilon, sample"
            )
        if self.action_frame not in ACTION_FRAMES:
            raise ConfigError(
                f"action_frame {self.action_frame!r} is unknown; valid: {', '.join(ACTION_FRAMES)}"
            )
        if self.num_keypoints not in (5, 7):
            raise ConfigError(
                f"num_keypoints is {self.num_keypoints}; valid layouts: 5 (K5), 7 (K7)"
            )
        if self.horizon % 2 ** (len(self.down_dims) - 1):
            raise ConfigError(
                f"horizon {self.horizon} must be divisible by 2**{len(self.down_dims) - 1}"
            )
        if not 1 <= self.inference_steps <= self.train_timesteps:
            raise ConfigError(f"inference_steps must be in [1, {self.train_timesteps}]")

    @property
    def action_dim(self) -> int:
        return self.num_keypoints * 9 + 2


@dataclass(frozen=True)
class TrainConfig:
    """Training run.

    Attributes:
        dataset: Directory of an exported store (``python -m services.policy.dataset``).
        out: Run directory (checkpoints ``last.pt`` and ``step_XXXXXX.pt``, ``metrics.jsonl``).
        steps: Optimizer steps in total (a resumed run continues up to it).
        batch_size, lr, weight_decay, warmup_steps: AdamW with linear warm-up then cosine decay.
        encoder_lr_scale: Learning-rate factor of a pretrained image encoder (DINOv2
            fine-tunes with a smaller rate, as UMI does; the CNN always trains at ``lr``).
        ema_power: EMA warm-up power (Diffusion Policy: 0.75); ema_max 0.9999.
        ckpt_every: Steps between checkpoints.
        seed: Seeds torch (model init, batches, noise) for a deterministic run.
        device: ``cpu``, ``cuda`` or ``auto``.
        num_threads: torch CPU threads (0: leave torch's default).
        resume: Continue from ``out/last.pt`` if it exists.
        val_fraction: Episodes held out for the validation loss.
        val_batches: Batches of held-out samples (fixed once) the validation loss averages.
        view_jitter_deg: Each training image's camera is turned by up to this about a
            random axis (uniform axis, angle uniform in [0, view_jitter_deg]) [deg]: the
            robot's wrist cameras look 5-25 deg away from the demonstrator's views (its
            body turns and leans under TWIST2, its wrists are at their pitch limit with
            the gripper pointing down), and a policy that never saw a turned view reads
            the turn as a displaced object (0: off). A pure rotation of the fisheye
            (``services.policy.train.rotate_views``): the gripper's own jaws turn with the
            view, which a rigidly mounted camera would not show.
        fisheye_fov_deg: The wrist cameras' equidistant field of view across the image
            side [deg] (the recorded images': ``world.fisheye.FisheyeLens.fov_deg``).
        crop_ratio: Training images are cropped to this share of their side at a random
            place and resized back (Diffusion Policy, UMI: ~0.9-0.95; 1: off).
        brightness, contrast, saturation: Colour jitter: each factor is drawn uniformly in
            [1 - j, 1 + j] per image (UMI: 0.3, 0.4, 0.5).
        hue: Colour jitter: the chroma turns by up to ±hue·π [rad] (UMI: 0.08).
        q_low_noise_rad: Standard deviation of the Gaussian noise added to every q_low
            history value of a training batch [rad] (0: none). At deployment the history
            comes from the tracked references (or the encoders), which differ from the
            demonstrations' retargeting by about a centimetre-radian; noise of that size
            teaches the policy not to read the task's phase from it.
    """

    dataset: str = "data/policy_store"
    out: str = "runs/policy"
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    steps: int = 20000
    batch_size: int = 64
    lr: float = 1e-4
    weight_decay: float = 1e-6
    warmup_steps: int = 500
    encoder_lr_scale: float = 0.1
    ema_power: float = 0.75
    ema_max: float = 0.9999
    ckpt_every: int = 1000
    log_every: int = 50
    seed: int = 0
    device: str = "auto"
    num_threads: int = 0
    resume: bool = True
    val_fraction: float = 0.1
    val_batches: int = 2
    view_jitter_deg: NonNegative[float] = 0.0
    fisheye_fov_deg: float = 140.0
    crop_ratio: float = 0.95
    brightness: float = 0.3
    contrast: float = 0.4
    saturation: float = 0.5
    hue: float = 0.08
    q_low_noise_rad: float = 0.02

    def __post_init__(self) -> None:
        check_bounds(self)
        if not 10.0 <= self.fisheye_fov_deg <= 180.0:
            raise ConfigError(f"fisheye_fov_deg must be in [10, 180], got {self.fisheye_fov_deg}")


@dataclass(frozen=True)
class ServiceConfig:
    """The inference service (``python -m services.policy``).

    Attributes:
        checkpoint: Trained checkpoint (``last.pt``); its EMA weights are used.
        calibration: Latency calibration JSON (``services/policy/latency.py``); None: zeros.
        executed_steps: Chunk steps executed before the next prediction (receding horizon).
            16 of 48 at 30 Hz = 533 ms: longer than a CPU chunk (CNN, DDIM 8) plus the
            robot's action latency, so steps survive the drop of past ones, and short
            enough to re-plan three times per chunk.
        max_obs_age_s: Observations (images, robot state) older than this are refused [s].
        workspace_margin_m: Decoded targets stay within the policy's keypoint box widened
            by this [m] (:mod:`services.policy.service`, step 4).
        q_low_source: Where the lower-body history comes from: ``reference`` (the tracked
            references' joints, as the training data's q_low is the retargeter's) or
            ``robot`` (the measured joints); :mod:`services.policy.service`, step 2.
        max_pair_skew_s: Largest left/right image stamp difference accepted [s].
        correct_camera_stamps: Subtract the calibrated camera latency from image stamps
            (only for cameras that publish uncorrected stamps; the bus contract has
            publishers correct them).
        inference_steps: DDIM steps (None: the checkpoint's).
        device: ``cpu``, ``cuda`` or ``auto``; num_threads: torch CPU threads (0: default).
        seed: Seeds the sampling noise.
    """

    checkpoint: str = "runs/policy/last.pt"
    bus: BusConfig = field(default_factory=BusConfig)
    calibration: str | None = None
    executed_steps: int = 16
    max_obs_age_s: float = 0.2
    workspace_margin_m: NonNegative[float] = 0.05
    q_low_source: Literal["reference", "robot"] = "reference"
    max_pair_skew_s: float = 0.02
    correct_camera_stamps: bool = False
    inference_steps: int | None = None
    device: str = "auto"
    num_threads: int = 0
    seed: int = 0
    service: str = "policy"

    def __post_init__(self) -> None:
        check_bounds(self)
        if self.q_low_source not in ("reference", "robot"):
            raise ConfigError(
                f"q_low_source {self.q_low_source!r} is unknown; valid: reference, robot"
            )


def from_dict(cls: type, data: dict[str, Any]):
    """Rebuild a (nested) config dataclass from ``dataclasses.asdict`` output."""
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        value = data[f.name]
        factory = f.default_factory
        default = factory() if factory is not dataclasses.MISSING else None
        if dataclasses.is_dataclass(default):
            value = from_dict(type(default), value)
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[f.name] = value
    return cls(**kwargs)
