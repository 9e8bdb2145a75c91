"""The BEV VQ tokenizer: a 3-channel task-driven map <-> a grid of discrete codes.

The map module G generates BEV maps as discrete tokens ("Pre-training the Map Module",
L_Map is a next-token log-likelihood), so the paper's maps live in a VQ codebook. This is
that tokenizer: a conv encoder with 16x downsampling (96 px -> 6x6 = 36 tokens, 192 -> 144,
384 -> 576: the budgets of "BEV Map Resolution and Token Budget"), a cosine-similarity
vector quantizer with EMA codebook updates and dead-code restarts, and a conv decoder that
predicts the three channels of "Map Supervision" (`mapdream.sim.bev`):

- occupancy: 3-way logits over {0 blocked, 128 unobserved, 255 free};
- distance: a 'traversable' logit (GT 0 means the agent cannot stand there) plus a
  regression in [0, 1] of the grey level 1..255 where traversable. The distance is a smooth,
  ordered field (128 + 127 * relative geodesic), so an L1 regression optimizes the grey-level
  MAE directly and keeps the head 2 channels wide at any size, where 256 classes would ignore
  the ordering and cost 256 output maps per pixel at 384 px;
- landmark: one logit for {0, 255}.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from mapdream.model.config import BEV_STRIDE, BEVTokenizerConfig

OCC_LEVELS = (0, 128, 255)  # occupancy class k <-> grey level OCC_LEVELS[k]
N_IN = 6  # encoder input planes: occupancy one-hot (3), distance, traversable, landmark
N_OUT = 6  # decoder output planes: occupancy logits (3), distance, traversable, landmark
MAP_CHANNELS = ("occupancy", "distance", "landmark")  # the GT BEV's channels, in order
ABSENT = (128, 0, 0)  # each channel's "nothing here": unobserved, no distance, no landmark


def check_bev(bev: torch.Tensor, size_px: int | None = None) -> None:
    """Raise ValueError unless `bev` is a uint8 tensor (B, S, S, 3) (S = size_px if given)."""
    if not isinstance(bev, torch.Tensor):
        raise ValueError(f"BEV must be a torch.Tensor, got {type(bev).__name__}")
    if bev.dtype != torch.uint8:
        raise ValueError(f"BEV must be uint8 in the GT code space, got dtype {bev.dtype}")
    if bev.ndim != 4 or bev.shape[-1] != 3:
        raise ValueError(
            f"BEV must have shape (B, S, S, 3) (occupancy, distance, landmark), "
            f"got {tuple(bev.shape)}"
        )
    if bev.shape[1] != bev.shape[2] or (size_px is not None and bev.shape[1] != size_px):
        want = f"{size_px}x{size_px}" if size_px is not None else "square"
        raise ValueError(f"BEV must be {want} pixels, got {bev.shape[1]}x{bev.shape[2]}")


def bev_to_input(bev: torch.Tensor) -> torch.Tensor:
    """uint8 (B, S, S, 3) -> float input planes (B, 6, S, S)."""
    occ, dist, lm = bev[..., 0], bev[..., 1], bev[..., 2]  # (B, S, S) each
    planes = [occ == level for level in OCC_LEVELS]
    trav = dist > 0
    planes += [dist.float() / 255.0, trav, lm > 127]
    return torch.stack([p.float() for p in planes], dim=1)


class ResBlock(nn.Module):
    """x + conv(gelu(conv(gelu(x)))); no normalization (small batches, fast on CPU)."""

    def __init__(self, ch: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(ch, ch, 3, padding=1)
        self.conv2 = nn.Conv2d(ch, ch, 3, padding=1)
        self.conv2.zero_init = True  # start as identity: stable without norm layers

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv2(F.gelu(self.conv1(F.gelu(x))))


class Encoder(nn.Module):
    """(B, 6, S, S) -> (B, code_dim, S/16, S/16): four stride-2 stages, then res blocks."""

    def __init__(self, cfg: BEVTokenizerConfig) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c_in = N_IN
        for i, c in enumerate(cfg.channels):
            layers.append(nn.Conv2d(c_in, c, 4, stride=2, padding=1))  # halves H and W
            layers.append(nn.GELU())
            if i == len(cfg.channels) - 2:  # one res block at S/8 (the bottleneck follows)
                layers.append(ResBlock(c))
            c_in = c
        for _ in range(cfg.bottleneck_blocks):  # token-grid context: each code sees neighbours
            layers.append(ResBlock(c_in))
        layers += [nn.GELU(), nn.Conv2d(c_in, cfg.code_dim, 1)]
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class Decoder(nn.Module):
    """(B, code_dim, S/16, S/16) -> (B, 6, S, S): the encoder's mirror, sub-pixel last stage.

    Three transposed-conv stages reach S/2; the last 2x is a pixel shuffle of 4 x 6 planes
    predicted at S/2. Full-resolution conv layers cost most of the time on a CPU for little
    gain: at S/2 each position still predicts its own 2x2 pixels, so 1-px walls survive.
    """

    def __init__(self, cfg: BEVTokenizerConfig) -> None:
        super().__init__()
        chans = list(reversed(cfg.channels))  # e.g. 128, 96, 64, 32
        layers: list[nn.Module] = [nn.Conv2d(cfg.code_dim, chans[0], 3, padding=1)]
        for _ in range(cfg.bottleneck_blocks):
            layers.append(ResBlock(chans[0]))
        for i, c in enumerate(chans[1:]):
            if i == 1:  # one res block at S/8, mirroring the encoder
                layers.append(ResBlock(chans[i]))
            layers.append(nn.GELU())
            layers.append(nn.ConvTranspose2d(chans[i], c, 4, stride=2, padding=1))  # 2x H, W
        c = chans[-1]
        layers += [
            nn.GELU(),
            nn.Conv2d(c, c, 3, padding=1),  # (B, c, S/2, S/2)
            nn.GELU(),
            nn.Conv2d(c, 4 * N_OUT, 1),  # (B, 24, S/2, S/2)
            nn.PixelShuffle(2),  # (B, 6, S, S)
        ]
        self.net = nn.Sequential(*layers)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.net(z)


class CosineVQ(nn.Module):
    """Nearest-code quantizer on the unit sphere, EMA codebook, dead-code restarts.

    Codes and encoder outputs are l2-normalized, so assignment is by cosine similarity and
    no code can win by norm alone. The codebook is an EMA of the (normalized) vectors assigned
    to each code (spherical k-means), not trained by gradient. Two guards against collapse:
    for the first `vq_warmup_steps` training steps the quantizer is bypassed (a plain
    autoencoder spreads the encoder outputs; quantizing from step 0 pulls them all onto one
    code), then the codebook is seeded from that batch; and codes unused for `restart_after`
    steps are re-seeded from the batch vectors worst served by their current code.
    """

    def __init__(self, cfg: BEVTokenizerConfig) -> None:
        super().__init__()
        self.decay = cfg.ema_decay
        self.restart_after = cfg.restart_after
        self.warmup = cfg.vq_warmup_steps
        k, d = cfg.codebook_size, cfg.code_dim
        self.register_buffer("codebook", F.normalize(torch.randn(k, d), dim=1))  # (K, D)
        self.register_buffer("embed_sum", self.codebook.clone())  # (K, D) EMA of sums
        self.register_buffer("idle_steps", torch.zeros(k, dtype=torch.long))  # (K,)
        self.register_buffer("steps", torch.tensor(0))  # training steps seen
        self.register_buffer("initialized", torch.tensor(False))

    def nearest(self, z: torch.Tensor) -> torch.Tensor:
        """Unit vectors (N, D) -> code indices (N,)."""
        return (z @ self.codebook.t()).argmax(dim=1)

    def _sample_far(self, z: torch.Tensor, n: int) -> torch.Tensor:
        """n vectors from z (N, D), drawn in proportion to their distance to the codebook."""
        err = 1 - (z @ self.codebook.t()).amax(dim=1)  # (N,) cosine distance to nearest code
        w = err.clamp(min=0) + 1e-6
        pick = torch.multinomial(w, n, replacement=n > z.shape[0])
        return F.normalize(z[pick] + 1e-3 * torch.randn_like(z[pick]), dim=1)  # (n, D)

    @torch.no_grad()
    def _update(self, z: torch.Tensor) -> None:
        """EMA step and dead-code restart from a training batch of unit vectors z (N, D)."""
        k = self.codebook.shape[0]
        if not bool(self.initialized):
            pick = torch.randint(0, z.shape[0], (k,), device=z.device)
            self.codebook.copy_(F.normalize(z[pick] + 1e-3 * torch.randn_like(z[pick]), dim=1))
            self.embed_sum.copy_(self.codebook)
            self.initialized.fill_(True)
        idx = self.nearest(z)  # (N,)
        sums = torch.zeros_like(self.embed_sum).index_add_(0, idx, z)  # (K, D)
        used = torch.bincount(idx, minlength=k) > 0  # (K,)
        self.embed_sum[used] = self.decay * self.embed_sum[used] + (1 - self.decay) * sums[used]
        self.codebook.copy_(F.normalize(self.embed_sum, dim=1))
        self.idle_steps.add_(1).masked_fill_(used, 0)
        dead = self.idle_steps >= self.restart_after
        n_dead = int(dead.sum())
        if n_dead:
            fresh = self._sample_far(z, n_dead)
            self.codebook[dead] = fresh
            self.embed_sum[dead] = fresh
            self.idle_steps[dead] = 0

    def forward(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """z (B, D, g, g) -> straight-through z_q (B, D, g, g), indices (B, g*g), commit loss."""
        b, d, g, _ = z.shape
        flat = F.normalize(z.permute(0, 2, 3, 1).reshape(-1, d), dim=1)  # (B*g*g, D)
        if self.training:
            self.steps += 1
            if self.steps <= self.warmup:  # autoencoder warm-up: no quantization yet
                idx = self.nearest(flat.detach())
                return (
                    flat.reshape(b, g, g, d).permute(0, 3, 1, 2),
                    idx.reshape(b, -1),
                    flat.new_zeros(()),
                )
            self._update(flat.detach())
        idx = self.nearest(flat.detach())  # (B*g*g,)
        q = self.codebook[idx]  # (B*g*g, D)
        commit = F.mse_loss(flat, q) * d  # mean squared distance to the code: z stays near it
        q_st = flat + (q - flat).detach()  # straight-through: decoder grads reach the encoder
        z_q = q_st.reshape(b, g, g, d).permute(0, 3, 1, 2)
        return z_q, idx.reshape(b, g * g), commit


def _init_weights(module: nn.Module) -> None:
    """He init, zero biases: PyTorch's default shrinks the signal layer by layer until the
    biases dominate and every encoder output points the same way (one code for all)."""
    if isinstance(module, nn.Conv2d | nn.ConvTranspose2d):
        if getattr(module, "zero_init", False):
            nn.init.zeros_(module.weight)
        else:
            nn.init.kaiming_normal_(module.weight, nonlinearity="relu")
        nn.init.zeros_(module.bias)


class BEVTokenizer(nn.Module):
    """VQ autoencoder over the 3-channel BEV image; `encode`/`decode` are the token interface."""

    def __init__(
        self, config: BEVTokenizerConfig | None = None, map_channels: tuple[str, ...] = MAP_CHANNELS
    ) -> None:
        super().__init__()
        config = BEVTokenizerConfig() if config is None else config
        if len(config.channels) != 4:
            raise ValueError(
                f"BEVTokenizerConfig.channels must have 4 stride-2 stages (16x), "
                f"got {config.channels}"
            )
        if config.bev_size_px % BEV_STRIDE:
            raise ValueError(
                f"bev_size_px must be a multiple of {BEV_STRIDE}, got {config.bev_size_px}"
            )
        if not map_channels or set(map_channels) - set(MAP_CHANNELS):
            raise ValueError(f"map_channels must be a non-empty subset of {MAP_CHANNELS}")
        self.config, self.map_channels = config, tuple(map_channels)
        self.encoder = Encoder(config)
        self.quantizer = CosineVQ(config)
        self.decoder = Decoder(config)
        self.apply(_init_weights)

    @property
    def n_tokens(self) -> int:
        return self.config.n_tokens

    def _check_tokens(self, tokens: torch.Tensor) -> None:
        if not isinstance(tokens, torch.Tensor) or tokens.dtype != torch.long:
            raise ValueError(f"tokens must be a LongTensor, got {getattr(tokens, 'dtype', tokens)}")
        if tokens.ndim != 2 or tokens.shape[1] != self.n_tokens:
            raise ValueError(
                f"tokens must have shape (B, {self.n_tokens}), got {tuple(tokens.shape)}"
            )
        if tokens.numel() and (tokens.min() < 0 or tokens.max() >= self.config.codebook_size):
            raise ValueError(f"token ids must be in [0, {self.config.codebook_size})")

    def keep_channels(self, bev: torch.Tensor) -> torch.Tensor:
        """The map with the channels this tokenizer leaves out set to their absent value."""
        check_bev(bev, self.config.bev_size_px)
        dropped = [i for i, c in enumerate(MAP_CHANNELS) if c not in self.map_channels]
        if not dropped:
            return bev
        bev = bev.clone()
        for i in dropped:
            bev[..., i] = ABSENT[i]
        return bev

    def forward(self, bev: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """uint8 (B, S, S, 3) -> output planes (B, 6, S, S), tokens (B, n), commit loss."""
        z = self.encoder(bev_to_input(self.keep_channels(bev)))  # (B, D, g, g)
        z_q, tokens, commit = self.quantizer(z)
        return self.decoder(z_q), tokens, commit

    @torch.no_grad()
    def encode(self, bev: torch.Tensor) -> torch.Tensor:
        """uint8 (B, S, S, 3) -> token ids LongTensor (B, n_tokens)."""
        z = self.encoder(bev_to_input(self.keep_channels(bev)))  # (B, D, g, g)
        d = z.shape[1]
        flat = F.normalize(z.permute(0, 2, 3, 1).reshape(-1, d), dim=1)  # (B*g*g, D)
        return self.quantizer.nearest(flat).reshape(bev.shape[0], self.n_tokens)

    def embed_codes(self, tokens: torch.Tensor) -> torch.Tensor:
        """Token ids (B, n_tokens) -> unit code vectors (B, n_tokens, code_dim)."""
        self._check_tokens(tokens)
        return self.quantizer.codebook[tokens]

    @torch.no_grad()
    def decode(self, tokens: torch.Tensor) -> torch.Tensor:
        """Token ids (B, n_tokens) -> uint8 BEV (B, S, S, 3) in the GT code space."""
        return planes_to_bev(self.decode_planes(self.embed_codes(tokens)))

    def decode_planes(self, codes: torch.Tensor) -> torch.Tensor:
        """Code vectors (B, n_tokens, code_dim) -> output planes (B, 6, S, S), differentiable.

        The map stage's pixel-space loss decodes the expected code vector under the map
        module's token distribution, so that near-identical codes count as near-right.
        """
        g = self.config.grid
        return self.decoder(codes.reshape(-1, g, g, codes.shape[-1]).permute(0, 3, 1, 2))

    def decode_expected(self, logits: torch.Tensor) -> torch.Tensor:
        """Logits over the codes (B, n_tokens, K) -> output planes of the expected (unit) code
        vector under their softmax (B, 6, S, S), differentiable (`decode_planes`)."""
        return self.decode_planes(F.normalize(logits.softmax(-1) @ self.quantizer.codebook, dim=-1))

    def loss(self, bev: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        """Training loss on uint8 (B, S, S, 3): total, and its parts as floats."""
        bev = self.keep_channels(bev)  # a left-out channel is learned as its constant
        out, _, commit = self(bev)
        total, parts = self.planes_loss(out, bev)
        total = total + self.config.commitment_beta * commit
        return total, {**parts, "commit": commit.item()}

    def planes_loss(
        self, out: torch.Tensor, bev: torch.Tensor, distance_weight: float | None = None
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """Pixel-space loss of output planes (B, 6, S, S) against uint8 maps (B, S, S, 3);
        `distance_weight` replaces the config's weight of the distance term."""
        bev = self.keep_channels(bev)
        occ_t = bev_occupancy_class(bev)  # (B, S, S) in {0, 1, 2}
        dist_t = bev[..., 1].float()  # (B, S, S)
        trav_t = (dist_t > 0).float()
        lm_t = (bev[..., 2] > 127).float()
        occ = F.cross_entropy(out[:, :3], occ_t)
        trav = F.binary_cross_entropy_with_logits(out[:, 4], trav_t)
        # distance L1 only where the agent can stand; units: fraction of the 1..255 range
        pred_d = torch.sigmoid(out[:, 3])
        dist = (
            torch.abs(pred_d - (dist_t - 1).clamp(min=0) / 254) * trav_t
        ).sum() / trav_t.sum().clamp(min=1)
        # landmarks cover ~1% of pixels: BCE with a positive weight plus a batch-level soft
        # Dice (IoU-like, blind to the imbalance); both are 0-safe when no landmark is in view
        lm_logit = out[:, 5]
        lm_bce = F.binary_cross_entropy_with_logits(
            lm_logit,
            lm_t,
            pos_weight=torch.tensor(self.config.landmark_pos_weight, device=lm_logit.device),
        )
        p = torch.sigmoid(lm_logit)
        dice = 1 - (2 * (p * lm_t).sum() + 1) / (p.sum() + lm_t.sum() + 1)
        if lm_t.sum() == 0:  # nothing to overlap: Dice would only repeat BCE, much slower
            dice = dice * 0
        w = self.config
        dw = w.distance_weight if distance_weight is None else distance_weight
        total = occ + trav + dw * dist + lm_bce + w.dice_weight * dice
        parts = {
            "occupancy": occ.item(),
            "traversable": trav.item(),
            "distance": dist.item(),
            "landmark_bce": lm_bce.item(),
            "landmark_dice": dice.item(),
        }
        return total, parts

    def reconstruction_metrics(self, pred: torch.Tensor, target: torch.Tensor) -> dict[str, float]:
        """Fidelity of decoded maps; see the module-level `reconstruction_metrics`."""
        return reconstruction_metrics(pred, target)

    def codebook_usage(self, tokens: torch.Tensor) -> float:
        """Fraction of the codebook that occurs in `tokens` (any shape)."""
        return codebook_usage(tokens, self.config.codebook_size)


def bev_occupancy_class(bev: torch.Tensor) -> torch.Tensor:
    """uint8 (B, S, S, 3) -> occupancy class (B, S, S) long: 0 blocked, 1 unobserved, 2 free."""
    occ = bev[..., 0]
    return (occ > 64).long() + (occ > 191).long()  # robust to off-level greys


def planes_to_bev(out: torch.Tensor) -> torch.Tensor:
    """Decoder planes (B, 6, S, S) -> uint8 BEV (B, S, S, 3), snapped to the GT levels."""
    levels = torch.tensor(OCC_LEVELS, dtype=torch.uint8, device=out.device)
    occ = levels[out[:, :3].argmax(dim=1)]  # (B, S, S)
    grey = 1 + torch.round(torch.sigmoid(out[:, 3]) * 254)  # 1..255
    dist = torch.where(out[:, 4] > 0, grey, torch.zeros_like(grey)).to(torch.uint8)
    lm = torch.where(out[:, 5] > 0, 255, 0).to(torch.uint8)
    return torch.stack([occ, dist, lm], dim=-1)


def reconstruction_metrics(
    pred: torch.Tensor | np.ndarray, target: torch.Tensor | np.ndarray
) -> dict[str, float]:
    """Pixel metrics of uint8 BEV maps (B, S, S, 3), pooled over the whole batch.

    occupancy_accuracy: 3-class pixel accuracy (most pixels are unobserved, so also
    occupancy_accuracy_observed: accuracy where the target is observed);
    distance_mae: mean |grey error| where the target is traversable (0.0 if nowhere);
    traversable_accuracy: agreement on distance == 0;
    landmark_iou: IoU of the 255 pixels over the batch, 1.0 when both are empty.
    """
    p = torch.as_tensor(pred)
    t = torch.as_tensor(target)
    check_bev(p)
    check_bev(t)
    if p.shape != t.shape:
        raise ValueError(f"pred and target shapes differ: {tuple(p.shape)} vs {tuple(t.shape)}")
    occ_ok = p[..., 0] == t[..., 0]
    observed = t[..., 0] != 128
    trav = t[..., 1] > 0
    err = (p[..., 1].int() - t[..., 1].int()).abs()
    lm_p, lm_t = p[..., 2] == 255, t[..., 2] == 255
    union = int((lm_p | lm_t).sum())
    return {
        "occupancy_accuracy": occ_ok.float().mean().item(),
        "occupancy_accuracy_observed": occ_ok[observed].float().mean().item()
        if observed.any()
        else 1.0,
        "distance_mae": err[trav].float().mean().item() if trav.any() else 0.0,
        "traversable_accuracy": ((p[..., 1] > 0) == trav).float().mean().item(),
        "landmark_iou": int((lm_p & lm_t).sum()) / union if union else 1.0,
    }


def codebook_usage(tokens: torch.Tensor, codebook_size: int) -> float:
    """Fraction of `codebook_size` codes that occur in `tokens`."""
    return torch.unique(tokens).numel() / codebook_size
