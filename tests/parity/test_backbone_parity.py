"""Our Flax backbone, loaded through the real converter, against PyTorch OpenVLA (timm + transformers).

Errors are max |ours - theirs| divided by max(1, std(theirs)) (activations of random O(1) weights grow to O(10)
in the residual stream, where float32 rounding alone is ~1e-6 relative). Tolerances: 2e-5 per module, 1e-4 for
the whole model, float32 throughout.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mosvla_jax.models.pretrained import load_pretrained
from tests.parity.conftest import Parity
from tests.parity.torch_setup import torch

pytestmark = pytest.mark.slow  # PyTorch reference models

MODULE_TOL = 2e-5
MODEL_TOL = 1e-4


def _max_error(ours: jax.Array, theirs: torch.Tensor) -> float:
    ours = np.asarray(ours, np.float64)
    theirs = theirs.detach().numpy().astype(np.float64)
    assert ours.shape == theirs.shape
    return float(np.max(np.abs(ours - theirs)) / max(1.0, np.std(theirs)))


@pytest.fixture(autouse=True)
def highest_precision():
    with jax.default_matmul_precision("highest"), torch.no_grad():
        yield


def test_vit_features_match_timm(parity: Parity) -> None:
    dino, siglip = parity.torch_model.features(parity.images)
    ours_dino = parity.model.vision["dino"](jnp.asarray(parity.images))
    ours_siglip = parity.model.vision["siglip"](jnp.asarray(parity.images))
    assert float(torch.abs(dino).mean()) > 0.1
    assert float(torch.abs(siglip).mean()) > 0.1
    assert _max_error(ours_dino, dino) < MODULE_TOL
    assert _max_error(ours_siglip, siglip) < MODULE_TOL


def test_projector_matches(parity: Parity) -> None:
    x = np.random.default_rng(1).standard_normal((2, 16, 80)).astype(np.float32)
    theirs = parity.torch_model.projector(torch.from_numpy(x))
    assert _max_error(parity.model.projector(jnp.asarray(x)), theirs) < MODULE_TOL


def test_decoder_hidden_states_and_logits_match(parity: Parity) -> None:
    llm = parity.torch_model.llm
    rng = np.random.default_rng(2)
    tokens = rng.integers(0, parity.torch_model.vocab_size, (2, 12))
    out = llm(input_ids=torch.from_numpy(tokens), output_hidden_states=True)
    embeddings = parity.model.llm.embed(jnp.asarray(tokens, jnp.int32))
    assert _max_error(embeddings, out.hidden_states[0]) < MODULE_TOL
    positions = jnp.broadcast_to(jnp.arange(12), (2, 12))
    causal = jnp.broadcast_to(jnp.tril(jnp.ones((12, 12), bool)), (2, 12, 12))
    hidden = parity.model.llm(embeddings, positions, causal)
    assert _max_error(hidden, out.hidden_states[-1]) < MODULE_TOL  # HF's last entry is after the final norm
    assert _max_error(parity.model.llm.logits(hidden), out.logits) < MODULE_TOL


def test_placeholder_hidden_states_match_end_to_end(parity: Parity) -> None:
    """The MoS-VLA path: images + right-padded prompts + 7 bidirectional zero placeholders."""
    theirs = parity.torch_model.placeholder_hidden(parity.images, parity.tokens, parity.token_mask)
    ours = parity.model.action_hidden_states(
        jnp.asarray(parity.images), jnp.asarray(parity.tokens), jnp.asarray(parity.token_mask)
    )
    assert float(torch.abs(theirs).mean()) > 0.1
    assert _max_error(ours, theirs) < MODEL_TOL


def test_causal_logits_match_end_to_end(parity: Parity) -> None:
    """OpenVLA's own forward (the token action head's input): logits at every valid position."""
    from mosvla_jax.models.token_actions import causal_logits

    theirs = parity.torch_model.causal_logits(parity.images, parity.tokens, parity.token_mask).numpy()
    ours = np.asarray(
        causal_logits(
            parity.model, jnp.asarray(parity.images), jnp.asarray(parity.tokens), jnp.asarray(parity.token_mask)
        )
    )
    num_patches = theirs.shape[1] - parity.tokens.shape[1]
    valid = np.concatenate(
        [parity.token_mask[:, :1], np.ones((len(parity.tokens), num_patches), bool), parity.token_mask[:, 1:]], axis=1
    )
    assert ours.shape == theirs.shape
    scale = max(1.0, float(np.std(theirs[valid])))
    assert float(np.max(np.abs(ours - theirs)[valid])) / scale < MODEL_TOL


def _small_embedding_inputs(parity: Parity) -> tuple[np.ndarray, torch.Tensor]:
    """Input embeddings of RMS 1e-3: there RMSNorm's eps (1e-6 vs Llama-2's 1e-5) changes the output a lot."""
    x = 1e-3 * np.random.default_rng(3).standard_normal((2, 9, parity.model.llm.embed_tokens.features))
    x = x.astype(np.float32)
    return x, parity.torch_model.llm.model(inputs_embeds=torch.from_numpy(x)).last_hidden_state


def _our_decoder(llm, x: np.ndarray) -> jax.Array:
    S = x.shape[1]
    positions = jnp.broadcast_to(jnp.arange(S), x.shape[:2])
    causal = jnp.broadcast_to(jnp.tril(jnp.ones((S, S), bool)), (x.shape[0], S, S))
    return llm(jnp.asarray(x), positions, causal)


def test_decoder_matches_on_small_inputs_where_eps_matters(parity: Parity) -> None:
    x, theirs = _small_embedding_inputs(parity)
    assert _max_error(_our_decoder(parity.model.llm, x), theirs) < MODULE_TOL


def test_wrong_rmsnorm_eps_fails_the_comparison(parity: Parity, tmp_path: Path) -> None:
    wrong_dir = tmp_path / "wrong_eps"
    shutil.copytree(parity.converted, wrong_dir)
    meta = json.loads((wrong_dir / "config.json").read_text())
    meta["model"]["llm"]["norm_eps"] = 1e-5  # Llama-2's paper value; OpenVLA's HF model runs with 1e-6
    (wrong_dir / "config.json").write_text(json.dumps(meta))
    wrong, _ = load_pretrained(wrong_dir)
    x, theirs = _small_embedding_inputs(parity)
    assert _max_error(_our_decoder(wrong.llm, x), theirs) > 100 * MODULE_TOL


def test_approximate_gelu_fails_the_comparison(parity: Parity, monkeypatch: pytest.MonkeyPatch) -> None:
    exact = jax.nn.gelu
    monkeypatch.setattr(jax.nn, "gelu", lambda x, approximate=True: exact(x, approximate=True))
    dino, siglip = parity.torch_model.features(parity.images)
    assert _max_error(parity.model.vision["dino"](jnp.asarray(parity.images)), dino) > 10 * MODULE_TOL
    assert _max_error(parity.model.vision["siglip"](jnp.asarray(parity.images)), siglip) > 10 * MODULE_TOL
    x = np.random.default_rng(1).standard_normal((2, 16, 80)).astype(np.float32)
    theirs = parity.torch_model.projector(torch.from_numpy(x))
    assert _max_error(parity.model.projector(jnp.asarray(x)), theirs) > 10 * MODULE_TOL


def test_greedy_action_tokens_match_hf_generate(parity: Parity) -> None:
    """OpenVLA's predict_action path: our batched KV-cached greedy decode (right-padded rows) against HF
    `generate` run on each row alone, unpadded."""
    from mosvla_jax.models.token_actions import generate_action_tokens

    ids, logits = generate_action_tokens(
        parity.model,
        jnp.asarray(parity.images),
        jnp.asarray(parity.tokens),
        jnp.asarray(parity.token_mask),
        num_actions=7,
    )
    for row in range(len(parity.tokens)):
        length = int(parity.token_mask[row].sum())
        embeddings = parity.torch_model.multimodal_embeddings(
            parity.images[row : row + 1], parity.tokens[row : row + 1, :length]
        )
        out = parity.torch_model.llm.generate(
            inputs_embeds=embeddings,
            max_new_tokens=7,
            do_sample=False,
            output_logits=True,
            return_dict_in_generate=True,
            pad_token_id=0,
            eos_token_id=None,
        )
        np.testing.assert_array_equal(np.asarray(ids[row]), out.sequences[0, -7:].numpy())
        theirs = torch.stack(out.logits, dim=1)[0]
        assert _max_error(logits[row], theirs) < MODEL_TOL


def test_bfloat16_compute_stays_close(parity: Parity) -> None:
    """model.dtype = "bfloat16" (float32 parameters, bf16 matmuls): the placeholder states and the causal
    logits stay within bf16 rounding of the float32 reference."""
    from mosvla_jax.models.token_actions import causal_logits, generate_action_tokens

    model, _ = load_pretrained(parity.converted, dtype="bfloat16")
    inputs = (jnp.asarray(parity.images), jnp.asarray(parity.tokens), jnp.asarray(parity.token_mask))
    theirs = parity.torch_model.placeholder_hidden(parity.images, parity.tokens, parity.token_mask)
    hidden = model.action_hidden_states(*inputs)
    assert hidden.dtype == jnp.bfloat16
    assert 1e-4 < _max_error(hidden, theirs) < 0.1  # really computed in bf16, and still close
    logits = np.asarray(causal_logits(model, *inputs), np.float32)
    full, _ = load_pretrained(parity.converted)
    reference = np.asarray(causal_logits(full, *inputs), np.float32)
    error = np.abs(logits - reference).max()
    assert 0 < error < 0.05 * np.abs(reference).max()  # bf16 rounding, not another function
    ids, _ = generate_action_tokens(model, *inputs)
    assert ids.shape == (3, 7)
