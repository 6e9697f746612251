"""Prompts and tokenisation.

OpenVLA's prompt is `In: What action should the robot take to {instruction lowercased}?\nOut:` read by
Llama-2's sentencepiece tokenizer. Tiny configs use a byte-level tokenizer with the same interface, so no
vocabulary file is needed: ids 0..3 are pad, bos, eos, unk and byte b has id b + 4.
"""

from __future__ import annotations

import numpy as np

PAD_ID, BOS_ID, EOS_ID, UNK_ID = 0, 1, 2, 3
_BYTE_OFFSET = 4


def build_prompt(instruction: str) -> str:
    """OpenVLA's inference prompt for one instruction (lowercased, otherwise kept as is)."""
    return f"In: What action should the robot take to {instruction.lower()}?\nOut:"


class ByteTokenizer:
    """UTF-8 bytes as tokens; vocabulary size 260."""

    vocab_size = 256 + _BYTE_OFFSET
    pad_id, bos_id, eos_id = PAD_ID, BOS_ID, EOS_ID

    def encode(self, text: str) -> list[int]:
        """Return `[bos] + byte ids` of `text`."""
        return [BOS_ID] + [b + _BYTE_OFFSET for b in text.encode("utf-8")]

    def decode(self, ids: list[int]) -> str:
        """Inverse of `encode` (special ids are dropped)."""
        return bytes(i - _BYTE_OFFSET for i in ids if i >= _BYTE_OFFSET).decode("utf-8", errors="replace")


def tokenize_prompts(instructions: list[str], tokenizer: ByteTokenizer, max_tokens: int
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
