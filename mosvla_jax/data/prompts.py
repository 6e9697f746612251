"""Prompts and tokenisation with sentencepiece (the tokenizer family of Llama-2 and so of OpenVLA).

OpenVLA's prompt is `In: What action should the robot take to {instruction lowercased}?\nOut:`. Real
checkpoints bring Llama-2's `tokenizer.model`; the generated default dataset brings a small BPE model trained
on its own prompts (with byte fallback, so any other text still encodes), written next to the data.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import sentencepiece as spm

PAD_ID, BOS_ID, EOS_ID, UNK_ID = 0, 1, 2, 3
TOKENIZER_FILE = "tokenizer.model"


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
        sentence_iterator=iter(prompts * 16), model_writer=model, vocab_size=vocab_size, model_type="bpe",
        byte_fallback=True, hard_vocab_limit=False, character_coverage=1.0, normalization_rule_name="identity",
        remove_extra_whitespaces=False, pad_id=PAD_ID, bos_id=BOS_ID, eos_id=EOS_ID, unk_id=UNK_ID,
        num_threads=1, minloglevel=2,
    )
    return model.getvalue()


class Tokenizer:
    """A sentencepiece tokenizer. `encode` prepends bos, as OpenVLA's Llama-2 tokenizer does."""

    def __init__(self, model_path: str | Path):
        path = Path(model_path)
        if not path.is_file():
            raise FileNotFoundError(f"no tokenizer model at {str(path)!r}")
        self._sp = spm.SentencePieceProcessor(model_file=str(path))
        self.pad_id, self.bos_id, self.eos_id = PAD_ID, BOS_ID, EOS_ID

    @property
    def vocab_size(self) -> int:
        """Number of token ids."""
        return self._sp.vocab_size()

    def encode(self, text: str) -> list[int]:
        """Return `[bos] + ids` of `text`."""
        return [self.bos_id] + self._sp.encode(text)

    def decode(self, ids: list[int]) -> str:
        """Inverse of `encode` (special ids are dropped)."""
        return self._sp.decode([i for i in ids if i > UNK_ID])


def tokenize_prompts(instructions: list[str], tokenizer: Tokenizer, max_tokens: int
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Tokenise the prompts of `instructions`, right-padded to `max_tokens`.

    Returns:
      tokens (P, max_tokens) int32 and mask (P, max_tokens) bool (True on real tokens).
    Raises:
      ValueError if a prompt is longer than `max_tokens` (raise `data.max_prompt_tokens`).
    """
    tokens = np.full((len(instructions), max_tokens), tokenizer.pad_id, np.int32)
    mask = np.zeros((len(instructions), max_tokens), bool)
    for row, instruction in enumerate(instructions):
        ids = tokenizer.encode(build_prompt(instruction))
        if len(ids) > max_tokens:
            raise ValueError(f"the prompt for {instruction!r} has {len(ids)} tokens, more than "
                             f"data.max_prompt_tokens={max_tokens}; raise data.max_prompt_tokens")
        tokens[row, : len(ids)] = ids
        mask[row, : len(ids)] = True
    return tokens, mask
