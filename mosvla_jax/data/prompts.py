"""Prompts and tokenisation with sentencepiece (the tokenizer family of Llama-2 and so of OpenVLA).

OpenVLA's prompt is `In: What action should the robot take to {instruction lowercased}?\nOut:`. Real
checkpoints bring Llama-2's `tokenizer.model`; the generated default dataset brings a small BPE model trained
on its own prompts (with byte fallback, so any other text still encodes), written next to the data.

Special ids come from the sentencepiece model itself (generated model: pad 0, bos 1, eos 2, unk 3; Llama-2:
unk 0, bos 1, eos 2 and no pad). OpenVLA's `predict_action` appends the empty piece "▁" (id 29871 in Llama-2's
vocabulary) after the prompt when it does not already end with it: `openvla_inference_tokens`.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import sentencepiece as spm

from mosvla_jax.errors import InvalidInputError

PAD_ID, BOS_ID, EOS_ID, UNK_ID = 0, 1, 2, 3  # ids of the generated tokenizer (`train_prompt_tokenizer`)
TOKENIZER_FILE = "tokenizer.model"
EMPTY_PIECE = "\u2581"  # "▁", sentencepiece's word-boundary piece
OPENVLA_EMPTY_PIECE_ID = 29871  # id of "▁" in Llama-2's tokenizer, the one OpenVLA appends at inference


def build_prompt(instruction: str) -> str:
    """OpenVLA's inference prompt for one instruction (lowercased, otherwise kept as is)."""
    return f"In: What action should the robot take to {instruction.lower()}?\nOut:"


def train_prompt_tokenizer(instructions: list[str], vocab_size: int) -> bytes:
    """Train a BPE sentencepiece model on the prompts of `instructions`; returns the serialised model.

    Normalisation is the identity and whitespace is kept (as Llama-2's tokenizer), so the newline in the prompt
    survives as a byte token. Ids 0..3 are pad, bos, eos, unk, as `Tokenizer` expects.
    """
    prompts = [build_prompt(i) for i in sorted(set(instructions))]
    model = io.BytesIO()
    spm.SentencePieceTrainer.train(
        sentence_iterator=iter(prompts * 16),
        model_writer=model,
        vocab_size=vocab_size,
        model_type="bpe",
        byte_fallback=True,
        hard_vocab_limit=False,
        character_coverage=1.0,
        normalization_rule_name="identity",
        remove_extra_whitespaces=False,
        pad_id=PAD_ID,
        bos_id=BOS_ID,
        eos_id=EOS_ID,
        unk_id=UNK_ID,
        num_threads=1,
        minloglevel=2,
    )
    return model.getvalue()


class Tokenizer:
    """A sentencepiece tokenizer. `encode` prepends bos, as OpenVLA's Llama-2 tokenizer does.

    bos, eos and pad ids are read from the model. A model without a pad id (Llama-2's has pad_id -1) pads
    with the `pad_id` argument (default 0); padding is always masked, so any id works (OpenVLA pads with
    32000, the id its embedding table adds).
    """

    def __init__(self, model_path: str | Path, pad_id: int = 0):
        path = Path(model_path)
        if not path.is_file():
            raise FileNotFoundError(f"no tokenizer model at {str(path)!r}")
        self._sp = spm.SentencePieceProcessor(model_file=str(path))
        self.bos_id, self.eos_id = self._sp.bos_id(), self._sp.eos_id()
        if self.bos_id < 0:
            raise InvalidInputError(f"the tokenizer model {str(path)!r} defines no bos token; prompts start with bos")
        self.pad_id = self._sp.pad_id() if self._sp.pad_id() >= 0 else int(pad_id)
        specials = (self.pad_id, self.bos_id, self.eos_id, self._sp.unk_id())
        self._special = frozenset(i for i in specials if i >= 0)

    @property
    def vocab_size(self) -> int:
        """Number of token ids."""
        return self._sp.vocab_size()

    @property
    def empty_piece_id(self) -> int | None:
        """Id of the piece "▁" (29871 in Llama-2's tokenizer), or None when the vocabulary has no such piece."""
        i = self._sp.piece_to_id(EMPTY_PIECE)
        return i if self._sp.id_to_piece(i) == EMPTY_PIECE else None

    def encode(self, text: str) -> list[int]:
        """Return `[bos] + ids` of `text`."""
        return [self.bos_id, *self._sp.encode(text)]

    def encode_for_inference(self, text: str) -> list[int]:
        """`encode`, then OpenVLA's inference rule (`openvla_inference_tokens`) when the vocabulary has "▁"."""
        ids = self.encode(text)
        empty = self.empty_piece_id
        return ids if empty is None else openvla_inference_tokens(ids, empty)

    def decode(self, ids: list[int]) -> str:
        """Inverse of `encode` (pad, bos, eos and unk ids are dropped)."""
        return self._sp.decode([i for i in ids if i not in self._special])


def openvla_inference_tokens(ids: list[int], empty_piece_id: int = OPENVLA_EMPTY_PIECE_ID) -> list[int]:
    """OpenVLA's `predict_action` rule: append the empty piece id unless `ids` already end with it.

    The id is 29871 for Llama-2's tokenizer (OpenVLA hard-codes it); for another vocabulary pass
    `Tokenizer.empty_piece_id`, or call `Tokenizer.encode_for_inference`. Returns a new list.
    """
    ids = list(ids)
    return ids if ids and ids[-1] == empty_piece_id else [*ids, int(empty_piece_id)]


class PromptEncoder:
    """Turns instructions into OpenVLA prompts as right-padded token rows: the one prompt tokeniser of every
    data source. Each distinct instruction is encoded once and cached.

    Args:
      tokenizer: the sentencepiece tokenizer; max_tokens: the prompt length L (`config.data.max_prompt_tokens`).
    """

    def __init__(self, tokenizer: Tokenizer, max_tokens: int):
        self.tokenizer = tokenizer
        self.max_tokens = int(max_tokens)
        self._ids: dict[str, list[int]] = {}

    def ids(self, instruction: str) -> list[int]:
        """The prompt ids of `instruction` (bos first, unpadded); InvalidInputError when longer than L."""
        ids = self._ids.get(instruction)
        if ids is None:
            ids = self.tokenizer.encode(build_prompt(instruction))
            if len(ids) > self.max_tokens:
                raise InvalidInputError(
                    f"the prompt for {instruction!r} has {len(ids)} tokens, more than "
                    f"data.max_prompt_tokens={self.max_tokens}; raise data.max_prompt_tokens"
                )
            self._ids[instruction] = ids
        return ids

    def __call__(self, instructions: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """Token rows of `instructions` (P,): tokens (P, L) int32 (pad id after the prompt) and mask (P, L) bool
        (True on real tokens)."""
        tokens = np.full((len(instructions), self.max_tokens), self.tokenizer.pad_id, np.int32)
        mask = np.zeros((len(instructions), self.max_tokens), bool)
        for row, instruction in enumerate(instructions):
            ids = self.ids(instruction)
            tokens[row, : len(ids)] = ids
            mask[row, : len(ids)] = True
        return tokens, mask


def tokenize_prompts(
    instructions: Sequence[str], tokenizer: Tokenizer, max_tokens: int
) -> tuple[np.ndarray, np.ndarray]:
    """`PromptEncoder(tokenizer, max_tokens)(instructions)`: tokens (P, max_tokens) int32 and mask (P, max_tokens)
    bool, for a one-off set of prompts. Raises InvalidInputError if a prompt is longer than `max_tokens`."""
    return PromptEncoder(tokenizer, max_tokens)(instructions)
