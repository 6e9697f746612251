"""ViT featurizer: shapes, timm layout, the skipped last block, and one block against numpy."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from scipy.special import erf

from configs.tiny import get_config
from mosvla_jax.errors import InvalidInputError
from mosvla_jax.models.vit import ViT, ViTBlock, sincos_2d_position_code

jax.config.update("jax_default_matmul_precision", "highest")


@pytest.fixture(scope="module")
def cfg():
    return get_config().model


@pytest.fixture(scope="module")
def dino(cfg) -> ViT:
    return ViT(cfg.vision.dino, cfg.image_size, rngs=nnx.Rngs(0))


def _images(B: int = 2, size: int = 32) -> jax.Array:
    return jax.random.uniform(jax.random.key(0), (B, size, size, 3))


def test_shapes_and_token_layout(cfg, dino):
    assert dino(_images()).shape == (2, 16, 32)
    # DINOv2-reg (timm no_embed_class): position embeddings for the patches only
    assert dino.pos_embed.shape == (1, 16, 32)
    assert dino.cls_token.shape == (1, 1, 32)
    assert dino.reg_token.shape == (1, 4, 32)
    assert dino.blocks.attn.qkv.kernel.shape == (2, 32, 96)
    assert dino.blocks.ls1.scale_factor.shape == (2, 32)

    siglip = ViT(cfg.vision.siglip, cfg.image_size, rngs=nnx.Rngs(1))
    assert siglip.cls_token is None
    assert siglip.reg_token is None
    assert siglip.blocks.ls1 is None
    assert siglip(_images()).shape == (2, 16, 32)

    plain = cfg.vision.dino.copy_and_resolve_references()
    plain.num_registers = 0  # class token without registers: the original ViT embeds the class position
    vit = ViT(plain, cfg.image_size, rngs=nnx.Rngs(2))
    assert vit.pos_embed.shape == (1, 17, 32)
    assert vit(_images()).shape == (2, 16, 32)


def test_patch_embed_is_a_strided_conv(dino):
    """The documented converter mapping: torch (out, 3, p, p) -> (p, p, 3, out) -> (p*p*3, out)."""
    x = _images()
    kernel = dino.patch_embed.proj.kernel[...].reshape(8, 8, 3, 32)
    conv = jax.lax.conv_general_dilated(x, kernel, (8, 8), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC"))
    ref = conv.reshape(2, 16, 32) + dino.patch_embed.proj.bias[...]
    np.testing.assert_allclose(np.asarray(dino.patch_embed(x)), np.asarray(ref), rtol=1e-5, atol=1e-5)


def _perturb_block(vit: ViT, index: int) -> ViT:
    """A copy of `vit` with O(1) noise added to every parameter of block `index`."""
    new = nnx.clone(vit)
    leaves, treedef = jax.tree.flatten(nnx.state(new.blocks))
    keys = jax.random.split(jax.random.key(3), len(leaves))
    noisy = [a.at[index].add(jax.random.normal(k, a.shape[1:])) for a, k in zip(leaves, keys, strict=True)]
    nnx.update(new.blocks, jax.tree.unflatten(treedef, noisy))
    return new


def test_last_block_is_skipped(dino):
    x = _images()
    out = dino(x)
    np.testing.assert_array_equal(np.asarray(_perturb_block(dino, 1)(x)), np.asarray(out))
    assert not np.allclose(np.asarray(_perturb_block(dino, 0)(x)), np.asarray(out), atol=1e-3)


def test_normalisation_uses_featurizer_statistics(cfg, dino):
    # shifting the mean by one std equals shifting the image by one std unit downwards
    moved = cfg.vision.dino.copy_and_resolve_references()
    moved.mean = tuple(m + s for m, s in zip(cfg.vision.dino.mean, cfg.vision.dino.std, strict=True))
    vit = ViT(moved, cfg.image_size, rngs=nnx.Rngs(9))
    nnx.update(vit, nnx.state(dino))
    x = _images()
    np.testing.assert_allclose(
        np.asarray(vit(x + jnp.asarray(cfg.vision.dino.std))), np.asarray(dino(x)), rtol=1e-4, atol=1e-5
    )


def test_block_matches_numpy(cfg):
    c = cfg.vision.dino.copy_and_resolve_references()
    block = ViTBlock(c, dtype=jnp.float32, rngs=nnx.Rngs(4))
    block.ls1.scale_factor[...] = jnp.linspace(0.5, 1.5, 32)  # O(1) so errors are not hidden by 1e-5
    block.ls2.scale_factor[...] = jnp.linspace(1.5, 0.5, 32)
    x = np.random.default_rng(0).normal(size=(2, 5, 32))
    out = np.asarray(block(jnp.asarray(x, jnp.float32)))

    P = jax.tree.map(lambda a: np.asarray(a, np.float64), nnx.to_pure_dict(nnx.state(block)))

    def ln(h, p):
        mu = h.mean(-1, keepdims=True)
        return (h - mu) / np.sqrt(((h - mu) ** 2).mean(-1, keepdims=True) + 1e-6) * p["scale"] + p["bias"]

    def lin(h, p):
        return h @ p["kernel"] + p["bias"]

    qkv = lin(ln(x, P["norm1"]), P["attn"]["qkv"]).reshape(2, 5, 3, 2, 16)
    q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]
    logits = np.einsum("bqhd,bkhd->bhqk", q, k) / 4.0
    p = np.exp(logits - logits.max(-1, keepdims=True))
    p /= p.sum(-1, keepdims=True)
    attn = lin(np.einsum("bhqk,bkhd->bqhd", p, v).reshape(2, 5, 32), P["attn"]["proj"])
    h = x + attn * P["ls1"]["scale_factor"]
    m = lin(ln(h, P["norm2"]), P["mlp"]["fc1"])
    m = lin(0.5 * m * (1 + erf(m / np.sqrt(2))), P["mlp"]["fc2"])  # exact GELU
    ref = h + m * P["ls2"]["scale_factor"]
    np.testing.assert_allclose(out, ref, rtol=1e-4, atol=1e-5)


def test_bad_inputs_are_refused(cfg, dino):
    with pytest.raises(InvalidInputError, match="image"):
        dino(_images(size=24))
    with pytest.raises(ValueError, match="patch_size"):
        ViT(cfg.vision.dino, 30, rngs=nnx.Rngs(0))


def test_sincos_position_code_separates_rows_and_columns():
    """The 2-D sine-cosine code: values in [-1, 1], one distinct row per patch, and the x quarter of the channels
    depends only on the column, the y quarter only on the row (grid rows first)."""
    code = np.asarray(sincos_2d_position_code(4, 32))
    assert code.shape == (16, 32)
    assert np.abs(code).max() <= 1.0
    assert len(np.unique(code.round(6), axis=0)) == 16
    grid = code.reshape(4, 4, 32)
    np.testing.assert_allclose(grid[:, :, :16], np.broadcast_to(grid[:1, :, :16], grid[:, :, :16].shape), atol=1e-6)
    np.testing.assert_allclose(grid[:, :, 16:], np.broadcast_to(grid[:, :1, 16:], grid[:, :, 16:].shape), atol=1e-6)
    with pytest.raises(ValueError, match="divisible by 4"):
        sincos_2d_position_code(4, 30)


def test_sincos_init_fills_the_patch_rows(cfg):
    """pos_embed_init="sincos" starts the patch rows of the position embedding at std x the code; an unknown
    initialisation name is refused."""
    vit_cfg = cfg.vision.dino.copy_and_resolve_references()
    vit_cfg.pos_embed_init, vit_cfg.pos_embed_init_std = "sincos", 0.5
    vit = ViT(vit_cfg, cfg.image_size, rngs=nnx.Rngs(0))
    side = cfg.image_size // vit_cfg.patch_size
    pos = np.asarray(vit.pos_embed[...])[0]
    np.testing.assert_allclose(
        pos[-side * side :], 0.5 * np.asarray(sincos_2d_position_code(side, vit_cfg.width)), atol=1e-6
    )
    vit_cfg.pos_embed_init = "zeros"
    with pytest.raises(ValueError, match="sincos"):
        ViT(vit_cfg, cfg.image_size, rngs=nnx.Rngs(0))
