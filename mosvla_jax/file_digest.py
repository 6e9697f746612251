"""sha256 digests of every file in a folder, written once the folder is complete and checked before it is read.

A checkpoint is only as good as its bytes: a flipped bit in an array file can restore without any error from the
reader, as different numbers. The digest names every file with its size and sha256, so a changed, truncated,
missing or extra file is found before anything reads it.
"""

from __future__ import annotations

import hashlib
import json
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

DIGEST_FILE = "mosvla_digest.json"
FORMAT = "mosvla_jax.file_digest/1"
_CHUNK = 4 * 1024**2


class DigestMismatchError(Exception):
    """The files of a folder are not the ones its digest names (the message says which file, and how)."""


def _files(folder: Path) -> list[str]:
    """Paths (relative, '/'-separated, sorted) of the regular files under `folder`, the digest itself excluded."""
    found = []
    for root, _, names in os.walk(folder):
        for name in names:
            relative = (Path(root) / name).relative_to(folder).as_posix()
            if relative != DIGEST_FILE:
                found.append(relative)
    return sorted(found)


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as file:
        while chunk := file.read(_CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


def _sha256s(folder: Path, names: list[str]) -> list[str]:
    """The sha256 (hex) of each of `names` under `folder`, hashed in parallel threads (hashlib releases the GIL)."""
    with ThreadPoolExecutor(max_workers=min(8, max(1, len(names)))) as pool:
        return list(pool.map(lambda name: _sha256(folder / name), names))


def folder_digest(folder: str | Path) -> dict[str, dict[str, int | str]]:
    """{relative path: {"size": bytes, "sha256": hex}} of every file under `folder` but the digest file."""
    folder = Path(folder)
    names = _files(folder)
    hashes = _sha256s(folder, names)
    return {name: {"size": (folder / name).stat().st_size, "sha256": h} for name, h in zip(names, hashes, strict=True)}


def write_digest(folder: str | Path, facts: dict | None = None) -> Path:
    """Write `folder/mosvla_digest.json` naming every file of the complete `folder`, with `facts` (JSON values
    the writer vouches for, e.g. that the arrays were finite), atomically. Returns its path."""
    folder = Path(folder)
    record = {"format": FORMAT, "facts": facts or {}, "files": folder_digest(folder)}
    target = folder / DIGEST_FILE
    staging = folder / f".{DIGEST_FILE}.incomplete"
    staging.write_text(json.dumps(record, indent=1, sort_keys=True) + "\n")
    os.replace(staging, target)
    return target


def has_digest(folder: str | Path) -> bool:
    """Whether `folder` holds a digest file (a folder written before digests, or whose writer stopped between
    completing it and writing the digest, has none)."""
    return (Path(folder) / DIGEST_FILE).is_file()


def verify_digest(folder: str | Path) -> dict:
    """Check every file of `folder` against its digest; returns the digest's facts.

    Raises:
      FileNotFoundError if `folder` has no digest file; DigestMismatchError (naming the first file that differs:
      changed, truncated, missing or extra) if the files are not the ones written, or if the digest itself is
      unreadable.
    """
    folder = Path(folder)
    raw = (folder / DIGEST_FILE).read_bytes()
    try:
        record = json.loads(raw.decode())
        expected = record["files"]
        facts = record["facts"]
        if record.get("format") != FORMAT or not isinstance(expected, dict) or not isinstance(facts, dict):
            raise ValueError("unexpected layout")
    except (ValueError, KeyError, TypeError) as error:
        raise DigestMismatchError(f"its digest {DIGEST_FILE} is damaged ({error})") from None
    present = _files(folder)
    extra = sorted(set(present) - set(expected))
    missing = sorted(set(expected) - set(present))
    if missing:
        raise DigestMismatchError(f"file {missing[0]!r} is missing")
    if extra:
        raise DigestMismatchError(f"file {extra[0]!r} was not written with the checkpoint")
    for name in present:
        entry = expected[name]
        if not isinstance(entry, dict):
            raise DigestMismatchError(f"its digest {DIGEST_FILE} is damaged (entry of {name!r})")
        size = (folder / name).stat().st_size
        if size != entry.get("size"):
            raise DigestMismatchError(f"file {name!r} has {size} bytes, {entry.get('size')} were written")
    for name, sha256 in zip(present, _sha256s(folder, present), strict=True):
        if sha256 != expected[name].get("sha256"):
            raise DigestMismatchError(f"the bytes of file {name!r} changed after it was written")
    return facts
