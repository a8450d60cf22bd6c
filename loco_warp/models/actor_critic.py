"""Proprio-vision token models (LocoMamba and the paper's baselines) as rsl-rl models.

One class, :class:`TokenModel`, covers every ``--policy``: it builds tokens from the ``proprio [N, 93]`` and
``depth [N, 4, 64, 64]`` groups, fuses them with a backbone, pools and maps to the output (actor: a
tanh-squashed Gaussian over actions; critic: a value)::

    prop token  = MLP(93 -> 256 -> 256) -> d                       [N, 1, d]
    vis tokens  = CNN patchify(4x64x64) -> (H/P)(W/P) tokens -> d  [N, T_v, d]
    U_t         = LN([prop; vis] + spatial-position emb + modality emb)
    backbone    = mamba: 2 Mamba layers scanning the 1+T_v tokens from the state left by step t-1
                  transformer: self-attention encoder over the same tokens (no memory across steps)
                  concat: no fusion, [prop feature ; projected mean vision feature]
    pool        = [prop-token output ; mean of vision-token outputs] -> MLP(256, 256) -> out

The Mamba variant is recurrent (``is_recurrent = True``): its state is ``(ssm [L, N, E*16], conv [L, N, E*3])``,
carried across control steps, zeroed at episode starts, and never modified in place. With
``state_reset_every`` K > 0 the trainer and the evaluation also drop it for every env every K control steps
(:meth:`~loco_warp.algorithms.LocoPPO.drop_state_on_schedule`, :class:`~loco_warp.evaluation.StateResets`): the
model then remembers at most K steps.
"""

from __future__ import annotations

import copy

import torch
import torch.nn as nn
from rsl_rl.modules import EmpiricalNormalization
from rsl_rl.utils import resolve_class, unpad_trajectories
from tensordict import TensorDict

from .mamba import MambaBackbone
from .scan import set_fast_math
from .storage import EPISODE_START

ACTIVATIONS = {"elu": nn.ELU, "relu": nn.ReLU}
"""Activations of the MLPs (proprio encoder, heads) by name."""


def _mlp(sizes, act=nn.ELU, last_act=True) -> nn.Sequential:
    layers = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2 or last_act:
            layers.append(act())
    return nn.Sequential(*layers)


class DepthTokenizer(nn.Module):
    """Compact CNN that turns a ``[B, C, 64, 64]`` depth stack into ``num_tokens`` tokens of width d.

    Grids: 256 tokens = 16x16 (P = 4), 64 = 8x8 (P = 8), 32 = 8x4 (P = 8 x 16), 16 = 4x4 (P = 16: the grid of the
    reference LocoTransformer's visual tokens, whose CNN ends on a 4x4 map).
    """

    GRIDS = {256: (16, 16), 64: (8, 8), 32: (8, 4), 16: (4, 4)}

    def __init__(self, in_channels: int, d_model: int, num_tokens: int = 16, image_hw=(64, 64),
                 channels_last: bool | None = None):
        super().__init__()
        if num_tokens not in self.GRIDS:
            raise ValueError(f"num_tokens must be one of {sorted(self.GRIDS)}, got {num_tokens}")
        gh, gw = self.GRIDS[num_tokens]
        h, w = image_hw
        self.stem = nn.Sequential(
            nn.Conv2d(in_channels, 32, 5, stride=2, padding=2), nn.ReLU(),
            nn.Conv2d(32, 64, 3, stride=2, padding=1), nn.ReLU(),
        )  # -> [B, 64, H/4, W/4]
        sh, sw = (h // 4) // gh, (w // 4) // gw
        self.patch = nn.Conv2d(64, d_model, kernel_size=(sh, sw), stride=(sh, sw))  # linear map of each patch
        self.num_tokens = num_tokens
        self.channels_last = channels_last
        """NHWC images into the CNN: True always, False never, None on the CPU only (oneDNN is faster so,
        docs/design.md#cpu-only-choices)."""

    def forward(self, depth: torch.Tensor) -> torch.Tensor:
        nhwc = self.channels_last if self.channels_last is not None else depth.device.type == "cpu"
        if nhwc:
            depth = depth.contiguous(memory_format=torch.channels_last)
        x = self.patch(self.stem(depth))  # [B, d, gh, gw]
        return x.flatten(2).transpose(1, 2)  # [B, T_v, d]


def select_groups(obs: TensorDict, groups: list[str], use_proprio: bool, use_depth: bool):
    """(proprio group name, depth group name) among ``groups``: the first 1-D ``[N, D]`` and the first image
    ``[N, C, H, W]`` group, or None where unused or absent."""
    proprio = next((g for g in groups if obs[g].dim() == 2), None) if use_proprio else None
    depth = next((g for g in groups if obs[g].dim() == 4), None) if use_depth else None
    if proprio is None and depth is None:
        raise ValueError(f"no usable observation group in {groups}")
    return proprio, depth


class TokenModel(nn.Module):
    """rsl-rl model (actor or critic) over proprio + depth tokens; see the module docstring."""

    is_recurrent: bool = False

    def __init__(
        self,
        obs: TensorDict,
        obs_groups: dict[str, list[str]],
        obs_set: str,
        output_dim: int,
        backbone: str = "mamba",
        use_proprio: bool = True,
        use_depth: bool = True,
        d_model: int = 128,
        num_tokens: int = 16,
        proprio_hidden: tuple[int, ...] = (256, 256),
        head_hidden: tuple[int, ...] = (256, 256),
        num_layers: int = 2,
        d_state: int = 16,
        d_conv: int = 4,
        expand: int = 2,
        num_heads: int = 4,
        scan_impl: str = "auto",
        scan_block: int = 256,
        scan_chunk: int = 16,
        scan_fast_math: bool = False,
        scan_reduce: str = "shuffle",
        scan_state_split: int = 1,
        scan_max_registers: int = 0,
        checkpoint_layers: bool = False,
        mixed_precision: bool = False,
        activation: str = "elu",
        proprio_normalization: bool = False,
        channels_last: bool | None = None,
        state_reset_every: int = 0,
        distribution_cfg: dict | None = None,
    ) -> None:
        super().__init__()
        if backbone not in ("mamba", "transformer", "concat", "mlp"):
            raise ValueError(f"unknown backbone '{backbone}'")
        if activation not in ACTIVATIONS:
            raise ValueError(f"unknown activation '{activation}'; available: {', '.join(ACTIVATIONS)}")
        # ELU (rsl-rl's default): ReLU heads can die and leave a constant action (docs/design.md#elu-mlps).
        act = ACTIVATIONS[activation]
        self.proprio_key, self.depth_key = select_groups(obs, obs_groups[obs_set], use_proprio, use_depth)
        self.backbone_type = backbone
        self.is_recurrent = backbone == "mamba"
        if not isinstance(state_reset_every, int) or state_reset_every < 0:
            raise ValueError(f"state_reset_every must be an integer >= 0, got {state_reset_every!r}")
        self.state_reset_every = state_reset_every if self.is_recurrent else 0
        """Control steps after which whoever rolls the model out drops its carried state for every env, on top
        of the episode starts (0: never; always 0 without a state)."""
        self.checkpoint_layers = checkpoint_layers
        self.mixed_precision = mixed_precision
        """Run the trunk under bf16 autocast (matmuls and convs in bf16; layer norms, the scan, the recurrent
        state, the heads' inputs and the distribution in fp32)."""
        self.d_model = d = d_model
        self.obs_groups = [g for g in (self.proprio_key, self.depth_key) if g is not None]

        if self.proprio_key is not None:
            p_dim = obs[self.proprio_key].shape[-1]
            self.proprio_dim = p_dim
            self.proprio_enc = nn.Sequential(_mlp((p_dim, *proprio_hidden), act), nn.Linear(proprio_hidden[-1], d))
            # running mean / std of the proprioception (rsl-rl's), updated by update_normalization
            self.proprio_norm = EmpiricalNormalization(p_dim) if proprio_normalization else nn.Identity()
        if self.depth_key is not None:
            c, h, w = obs[self.depth_key].shape[1:]
            self.depth_shape = (c, h, w)
            self.depth_enc = DepthTokenizer(c, d, num_tokens, (h, w), channels_last=channels_last)
        n_vis = num_tokens if self.depth_key is not None else 0
        n_prop = 1 if self.proprio_key is not None else 0
        self.n_prop, self.n_vis = n_prop, n_vis
        self.seq_len = n_prop + n_vis

        if backbone in ("mamba", "transformer"):
            self.pos_emb = nn.Parameter(torch.randn(self.seq_len, d) * 0.02)
            self.mod_emb = nn.Parameter(torch.randn(2, d) * 0.02)  # 0: proprio, 1: vision
            self.token_norm = nn.LayerNorm(d)
        if backbone == "mamba":
            set_fast_math(scan_fast_math)  # a Warp module option: one setting for the process (see set_fast_math)
            self.backbone = MambaBackbone(d, num_layers, d_state=d_state, d_conv=d_conv, expand=expand,
                                          scan_impl=scan_impl, scan_block=scan_block,
                                          scan_chunk=scan_chunk, scan_reduce=scan_reduce,
                                          scan_state_split=scan_state_split, scan_max_registers=scan_max_registers)
        elif backbone == "transformer":
            layer = nn.TransformerEncoderLayer(d, num_heads, dim_feedforward=2 * d, dropout=0.0, batch_first=True)
            self.backbone = nn.TransformerEncoder(layer, num_layers, enable_nested_tensor=False)
        elif backbone == "concat" and n_vis:
            self.vis_proj = nn.Linear(d, d)
        pooled = d * (n_prop + (1 if n_vis else 0))

        if distribution_cfg is not None:
            dist_class, dist_cfg = resolve_class(dict(distribution_cfg))
            self.distribution = dist_class(output_dim, **dist_cfg)
            head_out = self.distribution.input_dim
        else:
            self.distribution = None
            head_out = output_dim
        self.head = nn.Sequential(_mlp((pooled, *head_hidden), act), nn.Linear(head_hidden[-1], head_out))
        if self.distribution is not None:  # small initial actions
            nn.init.normal_(self.head[-1].weight, std=0.01)
            nn.init.zeros_(self.head[-1].bias)
        self.feature_dim = pooled
        """Width F of the pooled feature h_t."""
        self.hidden_state: tuple[torch.Tensor, torch.Tensor] | None = None
        self._share_features = False
        self._feature_cache = None

    # ---------------------------------------------------------------------------------------------
    def _tokens(self, proprio: torch.Tensor | None, depth: torch.Tensor | None) -> torch.Tensor:
        """[B, S, d] tokens of one control step (before any fusion)."""
        parts = []
        if proprio is not None:  # observations in the model's dtype (float32; float64 after .double())
            proprio = self.proprio_norm(proprio.to(self.proprio_enc[-1].weight.dtype))
            parts.append(self.proprio_enc(proprio)[:, None])
        if depth is not None:
            if depth.dtype == torch.uint8:
                depth = depth.float() / 255.0
            parts.append(self.depth_enc(depth.to(self.depth_enc.patch.weight.dtype)))
        tok = torch.cat(parts, dim=1)
        if self.backbone_type in ("mamba", "transformer"):
            mod = torch.cat([self.mod_emb[:1].expand(self.n_prop, -1), self.mod_emb[1:].expand(self.n_vis, -1)])
            tok = self.token_norm(tok + self.pos_emb + mod)
        return tok

    def _pool(self, out: torch.Tensor) -> torch.Tensor:
        feats = []
        if self.n_prop:
            feats.append(out[:, 0])
        if self.n_vis:
            vis = out[:, self.n_prop :].mean(dim=1)
            feats.append(self.vis_proj(vis) if self.backbone_type == "concat" else vis)
        return torch.cat(feats, dim=-1)

    def _inputs(self, obs: TensorDict, lead: int):
        """Flatten ``lead`` leading dims of each group: ``[T, B, ...] -> [T*B, ...]``."""
        p = obs[self.proprio_key] if self.proprio_key else None
        dep = obs[self.depth_key] if self.depth_key else None
        if lead == 2:
            p = p.flatten(0, 1) if p is not None else None
            dep = dep.flatten(0, 1) if dep is not None else None
        return p, dep

    def features(self, proprio, depth, state=None):
        """Pooled features ``[B, F]`` of one step and the new recurrent state (None if not recurrent)."""
        tok = self._tokens(proprio, depth)
        if self.backbone_type == "mamba":
            out, state = self.backbone(tok, state)
        elif self.backbone_type == "transformer":
            out = self.backbone(tok)
        else:
            out = tok
        return self._pool(out), state

    def trunk(self, obs: TensorDict, masks=None, hidden_state=None, advance: bool = True) -> torch.Tensor:
        """Pooled feature h_t (fp32), see :meth:`_trunk`; under bf16 autocast if ``mixed_precision``."""
        if not self.mixed_precision:
            return self._trunk(obs, masks, hidden_state, advance)
        with torch.autocast(device_type=obs[self.obs_groups[0]].device.type, dtype=torch.bfloat16):
            feat = self._trunk(obs, masks, hidden_state, advance)
        return feat.float()

    def _trunk(self, obs: TensorDict, masks=None, hidden_state=None, advance: bool = True) -> torch.Tensor:
        """Pooled feature h_t of every sample, before any head.

        Rollout (``masks is None``): ``[N, F]``; a recurrent model starts from its carried state and, if
        ``advance``, carries the new one (a new tensor, never in place). Update (``masks [T, B]``): a recurrent
        model scans the trajectories ``[T, B, ...]`` from ``hidden_state`` and returns ``[T, B, F]``: padded
        trajectories (rsl-rl's storage) or packed env rows whose ``obs["episode_start"] [T, B]`` marks where the
        state restarts (:class:`~loco_warp.models.storage.PackedRolloutStorage`);
        a non-recurrent one drops the padding first and returns ``[K, F]`` (K valid samples).
        """
        if masks is None:
            p, dep = self._inputs(obs, 1)
            if not self.is_recurrent:
                return self.features(p, dep)[0]
            b = (p if p is not None else dep).shape[0]
            state = self.hidden_state
            if state is None or state[0].shape[1] != b:
                state = self.backbone.zero_state(b, (p if p is not None else dep).device)
            feat, new_state = self.features(p, dep, state)
            if advance:
                self.hidden_state = new_state
            return feat
        if self.is_recurrent:  # trajectories [T, B, ...] from the stored start states
            t, b = masks.shape
            p, dep = self._inputs(obs, 2)
            tok = self._tokens(p, dep).view(t, b, self.seq_len, self.d_model)
            seq = tok.transpose(0, 1).reshape(b, t * self.seq_len, self.d_model)
            keep = None
            # packed env rows: the state restarts at each step that starts an episode (TensorDict has no `in`)
            if EPISODE_START in obs.keys():  # noqa: SIM118
                keep = torch.ones(b, t, self.seq_len, device=seq.device)
                keep[:, :, 0] = (~obs[EPISODE_START].bool()).t()
                keep = keep.view(b, t * self.seq_len)
            # Layer checkpointing is for GPU memory; on the CPU it would only add recompute.
            out, _ = self.backbone(seq, hidden_state, checkpoint_layers=self.checkpoint_layers and seq.is_cuda,
                                   keep=keep)
            out = out.view(b, t, self.seq_len, self.d_model).transpose(0, 1).reshape(t * b, self.seq_len, -1)
            return self._pool(out).view(t, b, -1)
        obs = unpad_trajectories(obs, masks)  # non-recurrent model handed padded trajectories
        p, dep = self._inputs(obs, obs.batch_dims)
        return self.features(p, dep)[0]

    def unpad(self, y: torch.Tensor, masks, obs: TensorDict | None = None) -> torch.Tensor:
        """Head outputs of :meth:`trunk` features -> one row per valid sample. Packed env rows (``obs`` holds
        ``episode_start``) have every step valid and come back as they are: rsl-rl's unpadding would select them
        with the all-true mask, a boolean index that waits for the device (a host sync) for the same tensor."""
        if masks is None or not self.is_recurrent:
            return y
        if obs is not None and EPISODE_START in obs.keys():  # noqa: SIM118 (TensorDict has no `in`)
            return y
        return unpad_trajectories(y, masks)

    def forward(self, obs: TensorDict, masks=None, hidden_state=None, stochastic_output: bool = False):
        feat = self.trunk(obs, masks, hidden_state)
        if self._share_features:  # a SharedValueHead reads these instead of running the trunk again
            self._feature_cache = (obs, masks, feat)
        y = self.unpad(self.head(feat), masks, obs)
        if self.distribution is not None:
            if stochastic_output:
                self.distribution.update(y)
                return self.distribution.sample()
            return self.distribution.deterministic_output(y)
        return y

    # --- recurrent-state API of rsl-rl ---------------------------------------------------------------
    def get_hidden_state(self):
        return self.hidden_state if self.is_recurrent else None

    def reset(self, dones: torch.Tensor | None = None, hidden_state=None) -> None:
        if not self.is_recurrent:
            return
        if hidden_state is not None:
            self.hidden_state = hidden_state
        elif self.hidden_state is not None:
            if dones is None:
                self.hidden_state = None
            else:
                keep = (~dones.bool()).view(1, -1, 1).to(self.hidden_state[0].dtype)
                self.hidden_state = tuple(h * keep for h in self.hidden_state)  # new tensors, never in place

    def detach_hidden_state(self, dones: torch.Tensor | None = None) -> None:
        if self.is_recurrent and self.hidden_state is not None:
            self.hidden_state = tuple(h.detach() for h in self.hidden_state)

    # --- distribution API -----------------------------------------------------------------------
    @property
    def output_mean(self):
        return self.distribution.mean

    @property
    def output_std(self):
        return self.distribution.std

    @property
    def output_entropy(self):
        return self.distribution.entropy

    @property
    def output_distribution_params(self):
        return self.distribution.params

    def get_output_log_prob(self, outputs):
        return self.distribution.log_prob(outputs)

    def get_kl_divergence(self, old_params, new_params):
        return self.distribution.kl_divergence(old_params, new_params)

    def update_normalization(self, obs) -> None:
        """Update the proprioception's running statistics (``proprio_normalization``) from ``obs[..., D]``, the
        rollout's observations flattened over time and envs (rsl-rl's PPO calls it once per update)."""
        if isinstance(getattr(self, "proprio_norm", None), EmpiricalNormalization):
            p = obs[self.proprio_key].reshape(-1, self.proprio_dim)
            self.proprio_norm.update(p.to(self.proprio_enc[-1].weight.dtype))

    # --- export ---------------------------------------------------------------------------------
    def as_jit(self) -> nn.Module:
        from .export import JitPolicy

        return JitPolicy(self)

    def as_onnx(self, verbose: bool = False) -> nn.Module:
        from .export import OnnxPolicy

        return OnnxPolicy(self)

    def clone_for_export(self) -> TokenModel:
        cache, self._feature_cache = self._feature_cache, None
        m = copy.deepcopy(self).cpu().eval()
        self._feature_cache = cache
        m.hidden_state = None
        m._share_features = False
        m.mixed_precision = False  # exported graphs are fp32
        return m
