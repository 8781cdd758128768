"""The PROFusion pose-regression network (METHOD §4), written from its description.

Layout (parameter names follow the released flat ``state_dict``)::

    patch_embed.proj            Conv2d(3 -> E, 16, 16)            colour patches -> tokens
    enc_blocks.N                ViT blocks (RoPE2D, freq 100; no absolute position embedding)
    enc_norm                    LayerNorm
    decoder_embed               Linear(E -> D)
    ponit_embedder (sic)        Conv2d(3 -> D, 16, 16) over the camera-frame XYZ map (metres)
    void_pe_token               [1, 1, D] geometry token used when a frame has no XYZ map
    mv_dec_blocks1.N            reference-frame stack (no cross-attention is run)
    mv_dec_blocks2.N            current-frame stack, cross-attends to the reference stack
    dec_norm                    LayerNorm
    pose_downstream_head2       proj -> 2 residual 1x1-conv blocks -> mean pool -> 2 MLPs -> fc_t, fc_rot

The decoder runs in lockstep: block ``i`` of the current stack cross-attends to the *input* of
block ``i`` of the reference stack (geometry tokens included). Geometry tokens are added to the
input of every decoder block of both stacks, so the reference stack depends on the reference frame
alone and its per-block inputs can be cached (see :class:`ReferenceMemory`).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["CONFIGS", "PoseNet", "ReferenceMemory", "RegressorConfig", "rotation_from_9d"]


@dataclass(frozen=True)
class RegressorConfig:
    """Sizes of one pose-regression network."""

    enc_dim: int = 1024
    """Encoder width E."""
    enc_depth: int = 24
    """Number of encoder blocks."""
    enc_heads: int = 16
    """Encoder attention heads."""
    dec_dim: int = 768
    """Decoder width D (also the geometry-token width)."""
    dec_depth: int = 12
    """Blocks per decoder stack."""
    dec_heads: int = 12
    """Decoder attention heads."""
    head_dim: int = 1024
    """Width of the pose head (proj output, residual convolutions, MLPs)."""
    mlp_ratio: float = 4.0
    """Hidden width of the transformer MLPs relative to the block width."""
    img_size: int = 224
    """Input side in pixels (square)."""
    patch: int = 16
    """Patch side in pixels."""
    rope_freq: float = 100.0
    """Base frequency of RoPE2D."""
    ref_cross_params: bool = True
    """Reference-stack blocks carry (unused) cross-attention weights ``norm2/cross_attn/norm_y`` and
    use ``norm3`` before their MLP, as DUSt3R-style decoder blocks do; False: plain blocks
    (``norm1, attn, norm2, mlp``). The loader picks whichever the checkpoint has."""

    @property
    def grid(self) -> int:
        return self.img_size // self.patch

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RegressorConfig:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


CONFIGS: dict[str, RegressorConfig] = {
    # The released architecture (ViT-L encoder, 2 x 12 base decoder blocks), ~540 M parameters.
    "vitl": RegressorConfig(),
    # Smaller widths for CPU training / inference (not compatible with the released weights).
    "vitb": RegressorConfig(enc_dim=768, enc_depth=12, enc_heads=12, dec_dim=512, dec_depth=6, dec_heads=8,
                            head_dim=512),
    "vits": RegressorConfig(enc_dim=384, enc_depth=12, enc_heads=6, dec_dim=256, dec_depth=4, dec_heads=4,
                            head_dim=256),
    # Unit tests only.
    "tiny": RegressorConfig(enc_dim=64, enc_depth=2, enc_heads=2, dec_dim=64, dec_depth=2, dec_heads=2,
                            head_dim=64, mlp_ratio=2.0),
}


# --------------------------------------------------------------------------------------------------
# RoPE2D


class RoPE2D(nn.Module):
    """Rotary position embedding on a 2-D patch grid.

    The head channels are split in two halves; the first rotates with the patch row, the second with
    the patch column, each with frequencies ``base ** (-2k / (C/2))``.
    """

    def __init__(self, base: float = 100.0) -> None:
        super().__init__()
        self.base = float(base)
        self._cache: dict[tuple[int, int, torch.device, torch.dtype], tuple[torch.Tensor, torch.Tensor]] = {}

    def _cos_sin(self, half: int, n_pos: int, device: torch.device, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
        key = (half, n_pos, device, dtype)
        if key not in self._cache:
            inv = 1.0 / (self.base ** (torch.arange(0, half, 2, device=device, dtype=torch.float32) / half))
            ang = torch.arange(n_pos, device=device, dtype=torch.float32)[:, None] * inv[None, :]
            ang = torch.cat([ang, ang], dim=-1)  # [n_pos, half]
            self._cache[key] = (ang.cos().to(dtype), ang.sin().to(dtype))
        return self._cache[key]

    @staticmethod
    def _rotate(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
        x1, x2 = x.chunk(2, dim=-1)
        return x * cos + torch.cat([-x2, x1], dim=-1) * sin

    def forward(self, x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        """``x`` [B, H, N, C], ``pos`` [N, 2] integer (row, col) -> rotated ``x``."""
        c = x.shape[-1]
        half = c // 2
        n_pos = int(pos.max().item()) + 1
        cos, sin = self._cos_sin(half, n_pos, x.device, x.dtype)
        xy, xx = x[..., :half], x[..., half:]
        ry = self._rotate(xy, cos[pos[:, 0]], sin[pos[:, 0]])
        rx = self._rotate(xx, cos[pos[:, 1]], sin[pos[:, 1]])
        return torch.cat([ry, rx], dim=-1)


# --------------------------------------------------------------------------------------------------
# Transformer pieces


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class SelfAttention(nn.Module):
    def __init__(self, dim: int, heads: int, rope: RoPE2D) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.rope = rope

    def forward(self, x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        q, k, v = self.qkv(x).reshape(b, n, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        q, k = self.rope(q, pos), self.rope(k, pos)
        y = F.scaled_dot_product_attention(q, k, v)
        return self.proj(y.transpose(1, 2).reshape(b, n, c))


class CrossAttention(nn.Module):
    def __init__(self, dim: int, heads: int, rope: RoPE2D) -> None:
        super().__init__()
        self.heads = heads
        self.projq = nn.Linear(dim, dim)
        self.projk = nn.Linear(dim, dim)
        self.projv = nn.Linear(dim, dim)
        self.proj = nn.Linear(dim, dim)
        self.rope = rope

    def forward(self, x: torch.Tensor, mem: torch.Tensor, pos: torch.Tensor, mem_pos: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        m = mem.shape[1]
        h = self.heads
        q = self.projq(x).reshape(b, n, h, c // h).transpose(1, 2)
        k = self.projk(mem).reshape(b, m, h, c // h).transpose(1, 2)
        v = self.projv(mem).reshape(b, m, h, c // h).transpose(1, 2)
        q, k = self.rope(q, pos), self.rope(k, mem_pos)
        y = F.scaled_dot_product_attention(q, k, v)
        return self.proj(y.transpose(1, 2).reshape(b, n, c))


def _ln(dim: int) -> nn.LayerNorm:
    return nn.LayerNorm(dim, eps=1e-6)


class EncoderBlock(nn.Module):
    """Pre-norm ViT block: ``norm1, attn, norm2, mlp``."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float, rope: RoPE2D) -> None:
        super().__init__()
        self.norm1 = _ln(dim)
        self.attn = SelfAttention(dim, heads, rope)
        self.norm2 = _ln(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x), pos)
        return x + self.mlp(self.norm2(x))


class DecoderBlock(nn.Module):
    """DUSt3R-style decoder block: self-attention, cross-attention to a memory, MLP.

    ``norm1 -> attn``; ``norm2`` (queries) and ``norm_y`` (memory) ``-> cross_attn``; ``norm3 -> mlp``.
    ``forward(x, pos, None, None)`` skips the cross-attention (the reference stack).
    """

    def __init__(self, dim: int, heads: int, mlp_ratio: float, rope: RoPE2D) -> None:
        super().__init__()
        self.norm1 = _ln(dim)
        self.attn = SelfAttention(dim, heads, rope)
        self.norm2 = _ln(dim)
        self.cross_attn = CrossAttention(dim, heads, rope)
        self.norm_y = _ln(dim)
        self.norm3 = _ln(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: torch.Tensor, pos: torch.Tensor, mem: torch.Tensor | None = None,
                mem_pos: torch.Tensor | None = None) -> torch.Tensor:
        x = x + self.attn(self.norm1(x), pos)
        if mem is not None:
            assert mem_pos is not None
            x = x + self.cross_attn(self.norm2(x), self.norm_y(mem), pos, mem_pos)
        return x + self.mlp(self.norm3(x))


class PlainDecoderBlock(EncoderBlock):
    """Reference-stack block without cross-attention weights (``ref_cross_params=False``)."""

    def forward(self, x: torch.Tensor, pos: torch.Tensor, mem: torch.Tensor | None = None,
                mem_pos: torch.Tensor | None = None) -> torch.Tensor:
        return super().forward(x, pos)


class PatchEmbed(nn.Module):
    def __init__(self, dim: int, patch: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=patch, stride=patch)

    def forward(self, img: torch.Tensor) -> torch.Tensor:
        return self.proj(img).flatten(2).transpose(1, 2)


# --------------------------------------------------------------------------------------------------
# Pose head


class ResConvBlock(nn.Module):
    """Three 1x1 convolutions with a skip: ``x + relu(c3(relu(c2(relu(c1(x))))))`` (a ReLU after each
    convolution, none after the sum; METHOD §3)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.res_conv1 = nn.Conv2d(dim, dim, 1)
        self.res_conv2 = nn.Conv2d(dim, dim, 1)
        self.res_conv3 = nn.Conv2d(dim, dim, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.res_conv1(x))
        y = F.relu(self.res_conv2(y))
        return x + F.relu(self.res_conv3(y))


def rotation_from_9d(m: torch.Tensor) -> torch.Tensor:
    """[..., 9] -> rotation [..., 3, 3]: rows normalised, nearest orthogonal matrix by SVD, det fixed to +1.

    Computed in float32 whatever the input dtype (SVD has no bf16 kernel).
    """
    m = m.float().reshape(*m.shape[:-1], 3, 3)
    m = m / m.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    u, _, vh = torch.linalg.svd(m)
    det = torch.det(u @ vh)
    d = torch.ones_like(m[..., 0])
    d = torch.cat([d[..., :2], det[..., None]], dim=-1)
    return u @ torch.diag_embed(d) @ vh


class PoseHead(nn.Module):
    """Tokens [B, N, D] -> (R [B,3,3] float32, t [B,3] float32 metres).

    The whole head runs in fp32 on fp32 tokens, whatever precision the transformer runs in (METHOD §3):
    its parameters stay fp32 when the network is cast (``.to(bfloat16)``, ``.half()``) and autocast is off
    inside it.
    """

    def __init__(self, dec_dim: int, width: int, grid: int) -> None:
        super().__init__()
        self.grid = grid
        self.proj = nn.Linear(dec_dim, width)
        self.res_conv = nn.ModuleList([ResConvBlock(width), ResConvBlock(width)])
        self.more_mlps = nn.Sequential(nn.Linear(width, width), nn.ReLU(), nn.Linear(width, width), nn.ReLU())
        self.fc_t = nn.Linear(width, 3)
        self.fc_rot = nn.Linear(width, 9)

    def _apply(self, fn, recurse: bool = True):
        def keep_fp32(t: torch.Tensor) -> torch.Tensor:  # casts move the head's tensors, never its precision
            out = fn(t)
            if t.is_floating_point() and t.dtype == torch.float32 and out.dtype != torch.float32:
                return t.to(out.device)
            return out

        return super()._apply(keep_fp32, recurse)

    def forward(self, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b, _n, _ = tokens.shape
        with torch.autocast(device_type=tokens.device.type, enabled=False):
            x = self.proj(tokens.float()).transpose(1, 2).reshape(b, -1, self.grid, self.grid)
            for blk in self.res_conv:
                x = blk(x)
            x = self.more_mlps(x.mean(dim=(2, 3)))
            return rotation_from_9d(self.fc_rot(x)), self.fc_t(x)


# --------------------------------------------------------------------------------------------------
# The network


@dataclass
class ReferenceMemory:
    """What the current-frame stack needs from a reference frame: the input of each reference block."""

    inputs: list[torch.Tensor]


class PoseNet(nn.Module):
    """Two-view pose regressor: ``forward(img_ref, xyz_ref, img_cur, xyz_cur) -> (R, t)`` of ``T_ref_cur``.

    Images are [B,3,S,S] in [-1, 1]; XYZ maps [B,3,S,S] in metres (camera frame, 0 = invalid) or None.
    """

    def __init__(self, cfg: RegressorConfig = CONFIGS["vitl"]) -> None:
        super().__init__()
        self.cfg = cfg
        e, d = cfg.enc_dim, cfg.dec_dim
        self.rope = RoPE2D(cfg.rope_freq)
        self.patch_embed = PatchEmbed(e, cfg.patch)
        self.enc_blocks = nn.ModuleList([EncoderBlock(e, cfg.enc_heads, cfg.mlp_ratio, self.rope)
                                         for _ in range(cfg.enc_depth)])
        self.enc_norm = _ln(e)
        self.decoder_embed = nn.Linear(e, d)
        ref_block = DecoderBlock if cfg.ref_cross_params else PlainDecoderBlock
        self.mv_dec_blocks1 = nn.ModuleList([ref_block(d, cfg.dec_heads, cfg.mlp_ratio, self.rope)
                                             for _ in range(cfg.dec_depth)])
        self.mv_dec_blocks2 = nn.ModuleList([DecoderBlock(d, cfg.dec_heads, cfg.mlp_ratio, self.rope)
                                             for _ in range(cfg.dec_depth)])
        self.dec_norm = _ln(d)
        self.void_pe_token = nn.Parameter(torch.zeros(1, 1, d))
        self.ponit_embedder = nn.Conv2d(3, d, kernel_size=cfg.patch, stride=cfg.patch)
        self.pose_downstream_head2 = PoseHead(d, cfg.head_dim, cfg.grid)
        self.register_buffer("patch_pos", self._grid_positions(), persistent=False)
        self.encoded_images = 0
        """Images run through the encoder so far (the inference cache is tested with it)."""
        if self.void_pe_token.device.type != "meta":
            self._init_weights()

    def _grid_positions(self, device: torch.device | str | None = None) -> torch.Tensor:
        g = self.cfg.grid
        rows, cols = torch.meshgrid(torch.arange(g, device=device), torch.arange(g, device=device), indexing="ij")
        return torch.stack([rows.flatten(), cols.flatten()], dim=1)

    def reset_buffers(self, device: torch.device | str = "cpu") -> None:
        """Recreate the non-persistent buffers (after building on ``meta`` and loading weights)."""
        self.patch_pos = self._grid_positions(device)

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        nn.init.normal_(self.void_pe_token, std=0.02)

    # -- pieces (used by the cached inference wrapper) --------------------------------------------

    def encode(self, img: torch.Tensor) -> torch.Tensor:
        """Colour [B,3,S,S] -> decoder-width tokens [B,N,D] (encoder + ``decoder_embed``)."""
        self.encoded_images += img.shape[0]
        pos = self.patch_pos
        x = self.patch_embed(img)
        for blk in self.enc_blocks:
            x = blk(x, pos)
        return self.decoder_embed(self.enc_norm(x))

    def geometry(self, xyz: torch.Tensor | None, batch: int, like: torch.Tensor) -> torch.Tensor:
        """Geometry tokens [B,N,D] of an XYZ map, or the void token where there is none."""
        if xyz is None:
            return self.void_pe_token.to(like.dtype).expand(batch, like.shape[1], -1)
        return self.ponit_embedder(xyz.to(like.dtype)).flatten(2).transpose(1, 2)

    def reference(self, tokens: torch.Tensor, geo: torch.Tensor) -> ReferenceMemory:
        """Run the reference stack (no cross-attention); keep each block's input."""
        pos = self.patch_pos
        inputs = []
        x = tokens
        for blk in self.mv_dec_blocks1:
            x = x + geo
            inputs.append(x)
            x = blk(x, pos)
        return ReferenceMemory(inputs)

    def current(self, tokens: torch.Tensor, geo: torch.Tensor, mem: ReferenceMemory) -> torch.Tensor:
        """Run the current stack, block i cross-attending to the input of reference block i."""
        pos = self.patch_pos
        x = tokens
        for blk, y in zip(self.mv_dec_blocks2, mem.inputs):
            if y.shape[0] != x.shape[0]:
                y = y.expand(x.shape[0], -1, -1)
            x = blk(x + geo, pos, y, pos)
        return self.dec_norm(x)

    def head(self, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.pose_downstream_head2(tokens)

    def forward(self, img_ref: torch.Tensor, xyz_ref: torch.Tensor | None, img_cur: torch.Tensor,
                xyz_cur: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        b = img_ref.shape[0]
        tok = self.encode(torch.cat([img_ref, img_cur], dim=0))  # one encoder pass for both views
        tok_ref, tok_cur = tok[:b], tok[b:]
        mem = self.reference(tok_ref, self.geometry(xyz_ref, b, tok_ref))
        out = self.current(tok_cur, self.geometry(xyz_cur, b, tok_cur), mem)
        return self.head(out)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
