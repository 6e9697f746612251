"""Vision transformer featurizer (timm `VisionTransformer` layout, as used by Prismatic / OpenVLA), Flax NNX.

Parameter names follow timm so a converter maps them one to one (Flax kernels are the transposed torch
weights; the `blocks` are stacked on a leading layer axis):

    patch_embed.proj.kernel    <- patch_embed.proj.weight (out, 3, p, p) permuted to (p, p, 3, out), reshaped
                                  to (p*p*3, out): patches are flattened in (row, column, channel) order
    patch_embed.proj.bias      <- patch_embed.proj.bias
    cls_token, reg_token       <- cls_token, reg_token            (only when the config has them)
    pos_embed                  <- pos_embed
    blocks.norm1 / norm2       <- blocks.{i}.norm1 / norm2        (LayerNorm weight -> scale, bias -> bias)
    blocks.attn.qkv / proj     <- blocks.{i}.attn.qkv / proj      (fused qkv, output order [q | k | v])
    blocks.ls1 / ls2           <- blocks.{i}.ls1 / ls2            (`scale_factor`: OpenVLA's name for timm's
                                                                   LayerScale `gamma`)
    blocks.mlp.fc1 / fc2       <- blocks.{i}.mlp.fc1 / fc2

timm's final `norm` (and SigLIP's `attn_pool`) are not built: OpenVLA's features never reach them.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx

from mosvla_jax.errors import InvalidInputError
from mosvla_jax.models.llama import compute_dtype
from mosvla_jax.models.sharding_hints import constrain


class LayerNorm32(nnx.LayerNorm):
    """`nnx.LayerNorm` whose statistics are computed in float32; returns the input's dtype."""

    def __call__(self, x: jax.Array, *args: Any, **kwargs: Any) -> jax.Array:
        """Normalise the last axis of x (..., dim) -> (..., dim), same dtype as x."""
        return super().__call__(x.astype(jnp.float32), *args, **kwargs).astype(x.dtype)


class LayerScale(nnx.Module):
    """Per-channel learned scale (timm LayerScale); takes and returns (..., dim)."""

    def __init__(self, dim: int, init_value: float = 1e-5):
        self.scale_factor = nnx.Param(jnp.full((dim,), init_value, jnp.float32))

    def __call__(self, x: jax.Array) -> jax.Array:
        """Scale x (..., dim) channel-wise."""
        return x * self.scale_factor[...].astype(x.dtype)


class PatchEmbed(nnx.Module):
    """Non-overlapping p x p patches through one linear map (timm's stride-p conv written as a Linear)."""

    def __init__(self, patch_size: int, width: int, *, dtype: Any, rngs: nnx.Rngs):
        self.patch_size = patch_size
        self.proj = nnx.Linear(patch_size * patch_size * 3, width, dtype=dtype, param_dtype=jnp.float32, rngs=rngs)

    def __call__(self, images: jax.Array) -> jax.Array:
        """Embed images (B, H, W, 3) -> (B, (H/p)*(W/p), width); patches row-major over the grid."""
        B, H, W, C = images.shape
        p = self.patch_size
        x = images.reshape(B, H // p, p, W // p, p, C).transpose(0, 1, 3, 2, 4, 5)
        return self.proj(x.reshape(B, (H // p) * (W // p), p * p * C))


class ViTAttention(nnx.Module):
    """timm multi-head self-attention with a fused qkv projection (with bias) and an output `proj`."""

    def __init__(self, width: int, heads: int, *, dtype: Any, rngs: nnx.Rngs):
        if width % heads:
            raise ValueError(f"ViT width {width} is not divisible by heads {heads}")
        self.heads = heads
        self.head_dim = width // heads
        self.qkv = nnx.Linear(width, 3 * width, dtype=dtype, param_dtype=jnp.float32, rngs=rngs)
        self.proj = nnx.Linear(width, width, dtype=dtype, param_dtype=jnp.float32, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        """Full (unmasked) attention over tokens: x (B, N, width) -> (B, N, width)."""
        B, N, _ = x.shape
        qkv = self.qkv(x).reshape(B, N, 3, self.heads, self.head_dim)
        q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]
        out = jax.nn.dot_product_attention(q, k, v)
        return self.proj(out.reshape(B, N, self.heads * self.head_dim))


class ViTMlp(nnx.Module):
    """fc1 -> exact GELU -> fc2; takes and returns (..., width)."""

    def __init__(self, width: int, mlp_dim: int, *, dtype: Any, rngs: nnx.Rngs):
        self.fc1 = nnx.Linear(width, mlp_dim, dtype=dtype, param_dtype=jnp.float32, rngs=rngs)
        self.fc2 = nnx.Linear(mlp_dim, width, dtype=dtype, param_dtype=jnp.float32, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        """Apply the MLP to x (..., width) -> (..., width)."""
        return self.fc2(jax.nn.gelu(self.fc1(x), approximate=False))


class ViTBlock(nnx.Module):
    """Pre-LN transformer block: x + ls1(attn(norm1(x))), then x + ls2(mlp(norm2(x))).

    LayerScale (`ls1`, `ls2`) exists only when `cfg.layerscale` is true (DINOv2); otherwise it is identity.
    """

    def __init__(self, cfg: Any, *, dtype: Any, rngs: nnx.Rngs):
        self.norm1 = LayerNorm32(cfg.width, epsilon=cfg.norm_eps, rngs=rngs)
        self.attn = ViTAttention(cfg.width, cfg.heads, dtype=dtype, rngs=rngs)
        self.norm2 = LayerNorm32(cfg.width, epsilon=cfg.norm_eps, rngs=rngs)
        self.mlp = ViTMlp(cfg.width, cfg.mlp_dim, dtype=dtype, rngs=rngs)
        scale = float(cfg.get("layerscale_init", 1e-5))
        self.ls1 = LayerScale(cfg.width, scale) if cfg.layerscale else None
        self.ls2 = LayerScale(cfg.width, scale) if cfg.layerscale else None

    def __call__(self, x: jax.Array) -> jax.Array:
        """Takes tokens (B, N, width), returns (B, N, width)."""
        h = self.attn(self.norm1(x))
        x = x + (self.ls1(h) if self.ls1 is not None else h)
        h = self.mlp(self.norm2(x))
        return x + (self.ls2(h) if self.ls2 is not None else h)


def sincos_2d_position_code(side: int, width: int) -> jax.Array:
    """A 2-D sine-cosine position code for a side x side patch grid, rows first: (side * side, width).

    A quarter of the channels each hold sin(x w), cos(x w), sin(y w), cos(y w) over geometrically spaced
    frequencies w (as in MAE); width must be a multiple of 4. Every value lies in [-1, 1].
    """
    if width % 4:
        raise ValueError(f"a 2-D sine-cosine position code needs a width divisible by 4, got {width}")
    quarter = width // 4
    frequencies = 1.0 / (10000.0 ** (jnp.arange(quarter) / quarter))
    ys, xs = jnp.meshgrid(jnp.arange(side, dtype=jnp.float32), jnp.arange(side, dtype=jnp.float32), indexing="ij")
    angles_x = xs.reshape(-1, 1) * frequencies
    angles_y = ys.reshape(-1, 1) * frequencies
    return jnp.concatenate([jnp.sin(angles_x), jnp.cos(angles_x), jnp.sin(angles_y), jnp.cos(angles_y)], axis=1)


class ViT(nnx.Module):
    """One Prismatic featurizer: a ViT whose features are the patch tokens of its second-to-last block.

    Args:
      cfg: one entry of `config.model.vision` (width, depth, heads, mlp_dim, patch_size, num_registers,
        class_token, layerscale, mean, std, norm_eps; optional pos_embed_init_std (timm's 0.02),
        pos_embed_init ("normal", or "sincos": the patch rows start at pos_embed_init_std, default 1.0, times
        `sincos_2d_position_code`) and layerscale_init (timm's 1e-5), for randomly initialised models).
      image_size: side of the square input images (pixels); must be a multiple of `cfg.patch_size`.
      dtype: compute dtype name ("float32" / "bfloat16"); parameters are always float32.
      remat: rematerialise each block in the backward pass.

    Token order is timm's: [class token] [registers] [patches]. The position embedding covers the patches,
    plus the class token only for models without registers: timm builds DINOv2-with-registers with
    `no_embed_class=True` (the class token's original position embedding is folded into `cls_token` when
    the checkpoint is converted), so neither class nor register tokens get one there.

    All `depth` blocks are built (so a checkpoint loads one to one) but only the first `depth - 1` run:
    OpenVLA reads `get_intermediate_layers(n={depth - 2})`, the output of the second-to-last block, without
    the final norm.
    """

    def __init__(self, cfg: Any, image_size: int, *, dtype: str = "float32", remat: bool = False, rngs: nnx.Rngs):
        p = int(cfg.patch_size)
        if image_size % p:
            raise ValueError(f"image_size {image_size} is not a multiple of the ViT patch_size {p}")
        if cfg.depth < 2:
            raise ValueError(f"a featurizer needs depth >= 2 (features come from block depth-2), got {cfg.depth}")
        if len(cfg.mean) != 3 or len(cfg.std) != 3:
            raise ValueError("ViT mean and std need 3 entries (RGB)")
        self.dtype = compute_dtype(dtype)
        self.remat = bool(remat)
        self.image_size = int(image_size)
        self.patch_size = p
        self.depth = int(cfg.depth)
        self.width = int(cfg.width)
        self.num_patches = (image_size // p) ** 2
        self.num_registers = int(cfg.num_registers)
        self.mean = tuple(float(m) for m in cfg.mean)
        self.std = tuple(float(s) for s in cfg.std)
        self.patch_embed = PatchEmbed(p, self.width, dtype=self.dtype, rngs=rngs)
        init = nnx.initializers.normal(0.02)
        self.cls_token = nnx.Param(init(rngs.params(), (1, 1, self.width))) if cfg.class_token else None
        self.reg_token = (
            nnx.Param(init(rngs.params(), (1, self.num_registers, self.width))) if self.num_registers else None
        )
        self.embed_class = bool(cfg.class_token) and not self.num_registers
        num_pos = self.num_patches + int(self.embed_class)
        pos_init = nnx.initializers.normal(float(cfg.get("pos_embed_init_std", 0.02)))
        pos = pos_init(rngs.params(), (1, num_pos, self.width))
        kind = str(cfg.get("pos_embed_init", "normal"))
        if kind == "sincos":  # patches start from a 2-D sine-cosine code; a class token row keeps its draw
            grid = sincos_2d_position_code(image_size // p, self.width)
            pos = pos.at[0, num_pos - self.num_patches :].set(float(cfg.get("pos_embed_init_std", 1.0)) * grid)
        elif kind != "normal":
            raise ValueError(f"pos_embed_init={kind!r} is not an initialisation; choose 'normal' or 'sincos'")
        self.pos_embed = nnx.Param(pos)

        @nnx.split_rngs(splits=self.depth)
        @nnx.vmap(in_axes=(0,), out_axes=0)
        def make_blocks(rngs: nnx.Rngs) -> ViTBlock:
            return ViTBlock(cfg, dtype=self.dtype, rngs=rngs)

        self.blocks = make_blocks(rngs)

    def __call__(self, images: jax.Array) -> jax.Array:
        """Featurise images.

        Takes images (B, image_size, image_size, 3) float in [0, 1]; normalises them with this featurizer's
        mean/std and returns the patch tokens after block depth-2, (B, num_patches, width), compute dtype.
        """
        if images.ndim != 4 or images.shape[1:] != (self.image_size, self.image_size, 3):
            raise InvalidInputError(
                f"ViT expects images of shape (B, {self.image_size}, {self.image_size}, 3), got "
                f"{tuple(images.shape)}; resize them to config.model.image_size first"
            )
        B = images.shape[0]
        x = (images.astype(jnp.float32) - jnp.asarray(self.mean)) / jnp.asarray(self.std)
        x = self.patch_embed(x.astype(self.dtype))
        pos = self.pos_embed[...].astype(x.dtype)
        prefix = []
        if self.cls_token is not None:
            prefix.append(jnp.broadcast_to(self.cls_token[...].astype(x.dtype), (B, 1, self.width)))
        if self.embed_class:  # original ViT: the class token is part of the position-embedded sequence
            x = jnp.concatenate([*prefix, x], axis=1) + pos
        else:
            x = x + pos
            if self.reg_token is not None:
                prefix.append(
                    jnp.broadcast_to(self.reg_token[...].astype(x.dtype), (B, self.num_registers, self.width))
                )
            x = jnp.concatenate([*prefix, x], axis=1)
        num_prefix = x.shape[1] - self.num_patches

        # run blocks 0 .. depth-2 only: slice the stacked parameters instead of running the last block
        graphdef, state = nnx.split(self.blocks)
        used = nnx.merge(graphdef, jax.tree.map(lambda a: a[: self.depth - 1], state))

        def body(h: jax.Array, block: ViTBlock) -> jax.Array:
            return constrain(block(constrain(h)))

        if self.remat:
            body = nnx.remat(body)
        x = nnx.scan(body, in_axes=(nnx.Carry, 0), out_axes=nnx.Carry)(x, used)
        return x[:, num_prefix:]
