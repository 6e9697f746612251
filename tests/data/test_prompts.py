"""Tokenizer special ids read from the sentencepiece model, and OpenVLA's inference rule (the "▁" token)."""

import io

import pytest
import sentencepiece as spm

from mosvla_jax.data.prompts import (
    EMPTY_PIECE,
    OPENVLA_EMPTY_PIECE_ID,
    Tokenizer,
    build_prompt,
    openvla_inference_tokens,
    tokenize_prompts,
    train_prompt_tokenizer,
)

INSTRUCTIONS = ["pick up the red block", "open the drawer", "push the blue block left"]


@pytest.fixture(scope="module")
def generated(tmp_path_factory) -> Tokenizer:
    path = tmp_path_factory.mktemp("gen") / "tokenizer.model"
    path.write_bytes(train_prompt_tokenizer(INSTRUCTIONS, 300))
    return Tokenizer(path)


@pytest.fixture(scope="module")
def llama_like(tmp_path_factory) -> Tokenizer:
    """Llama-2's id layout: unk 0, bos 1, eos 2, no pad."""
    model = io.BytesIO()
    spm.SentencePieceTrainer.train(
        sentence_iterator=iter([build_prompt(i) for i in INSTRUCTIONS] * 16),
        model_writer=model,
        vocab_size=300,
        model_type="bpe",
        byte_fallback=True,
        hard_vocab_limit=False,
        character_coverage=1.0,
        normalization_rule_name="identity",
        unk_id=0,
        bos_id=1,
        eos_id=2,
        pad_id=-1,
        num_threads=1,
        minloglevel=2,
    )
    path = tmp_path_factory.mktemp("llama") / "tokenizer.model"
    path.write_bytes(model.getvalue())
    return Tokenizer(path, pad_id=300)  # one past the vocabulary, as OpenVLA pads with 32000


def test_generated_tokenizer_ids_are_unchanged(generated):
    assert (generated.pad_id, generated.bos_id, generated.eos_id) == (0, 1, 2)
    ids = generated.encode(build_prompt(INSTRUCTIONS[0]))
    assert ids[0] == 1
    assert generated.decode(ids) == build_prompt(INSTRUCTIONS[0])
    tokens, mask = tokenize_prompts(INSTRUCTIONS[:2], generated, 64)
    assert (tokens[~mask] == 0).all()
    assert list(tokens[0, : len(ids)]) == ids


def test_ids_come_from_the_model_and_pad_falls_back(llama_like):
    assert (llama_like.bos_id, llama_like.eos_id, llama_like.pad_id) == (1, 2, 300)
    tokens, mask = tokenize_prompts(INSTRUCTIONS[:2], llama_like, 64)
    assert (tokens[~mask] == 300).all()
    assert (tokens[:, 0] == 1).all()
    ids = llama_like.encode(build_prompt(INSTRUCTIONS[1]))
    assert llama_like.decode([*ids, 300, 2, 0]) == build_prompt(INSTRUCTIONS[1])  # specials dropped


def test_openvla_inference_rule(llama_like):
    assert openvla_inference_tokens([1, 5, 9]) == [1, 5, 9, OPENVLA_EMPTY_PIECE_ID]
    assert openvla_inference_tokens([1, 5, OPENVLA_EMPTY_PIECE_ID]) == [1, 5, OPENVLA_EMPTY_PIECE_ID]
    ids = [1, 5]
    openvla_inference_tokens(ids)
    assert ids == [1, 5]  # a new list; the input is kept
    empty = llama_like.empty_piece_id
    assert empty is not None
    assert llama_like._sp.id_to_piece(empty) == EMPTY_PIECE
    prompt = build_prompt(INSTRUCTIONS[0])
    ids = llama_like.encode_for_inference(prompt)
    assert ids == [*llama_like.encode(prompt), empty]
    assert openvla_inference_tokens(ids, empty) == ids  # already ends with it: unchanged
