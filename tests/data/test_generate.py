"""The generated default dataset: deterministic, real RLDS on disk, and round-trips through the reader."""

import json

import numpy as np

from mosvla_jax.data.rlds import dataset_path, open_builder, read_episodes
from mosvla_jax.data.world.generate import (
    FINGERPRINT_FILE,
    generate_default_dataset,
    lab_episodes,
    stale_reason,
    write_rlds_dataset,
)
from tests.conftest import small_config


def _config(root):
    config = small_config("mos_vla", root, root)
    labs = config.data.datasets
    keep = ["lab_rot000_g10", "heldout_mirror"]
    for name in list(labs.keys()):
        if name not in keep:
            del labs[name]
    config.data.generator.train_episodes, config.data.generator.val_episodes = 3, 2
    return config


def test_generation_is_deterministic(tmp_path):
    config = _config(tmp_path / "a")
    generate_default_dataset(config.data)
    generate_default_dataset(config.data, tmp_path / "b")
    for name in config.data.datasets:
        for split in ("train", "val"):
            files_a = sorted(dataset_path(tmp_path / "a", name).glob(f"*-{split}.tfrecord*"))
            files_b = sorted(dataset_path(tmp_path / "b", name).glob(f"*-{split}.tfrecord*"))
            assert files_a
            assert [f.read_bytes() for f in files_a] == [f.read_bytes() for f in files_b]


def test_round_trip_through_rlds_reader(tmp_path):
    config = _config(tmp_path)
    generate_default_dataset(config.data)
    builder = open_builder(tmp_path, "heldout_mirror")
    info = json.loads((dataset_path(tmp_path, "heldout_mirror") / "dataset_info.json").read_text())
    assert {s["name"] for s in info["splits"]} == {"train", "val"}
    expected = lab_episodes(
        "heldout_mirror", config.data.datasets.heldout_mirror, config.data.generator, config.data.image_size, "val"
    )
    episodes = read_episodes(builder, "val")
    assert len(episodes) == len(expected) == 2
    for got, want in zip(episodes, expected, strict=True):
        np.testing.assert_array_equal(got["observation"]["image"], want.images)  # PNG is lossless
        np.testing.assert_allclose(got["action"], want.actions)
        assert got["language_instruction"][0].decode() == want.instruction
        assert got["is_first"][0]
        assert got["is_last"][-1]
        assert not got["is_last"][:-1].any()


def test_regenerates_only_changed_labs(tmp_path):
    config = _config(tmp_path)
    assert sorted(generate_default_dataset(config.data)) == sorted(config.data.datasets)
    assert generate_default_dataset(config.data) == []
    config.data.datasets.heldout_mirror.gain = 0.5
    assert generate_default_dataset(config.data) == ["heldout_mirror"]
    actions = read_episodes(open_builder(tmp_path, "heldout_mirror"), "train")[0]["action"]
    assert np.abs(actions[:, :3]).max() <= 0.5 + 0.3  # gain applied (noise std 0.05)
    assert not list(tmp_path.glob(".tmp_*")), "temporary folders must not be left behind"


def test_a_damaged_file_is_found_and_its_lab_regenerated(tmp_path, capsys):
    """A truncated tfrecord, or one byte changed in any file, is not reported up to date: that lab (only) is
    written again, whole."""
    config = _config(tmp_path)
    generate_default_dataset(config.data)
    record = sorted(dataset_path(tmp_path, "heldout_mirror").glob("*-train.tfrecord*"))[0]
    whole = record.read_bytes()
    record.write_bytes(whole[:-10])
    assert generate_default_dataset(config.data) == ["heldout_mirror"]
    assert "regenerating lab 'heldout_mirror'" in capsys.readouterr().out
    assert record.read_bytes() == whole
    info = dataset_path(tmp_path, "lab_rot000_g10") / "dataset_info.json"
    info.write_text(info.read_text().replace('"', "'", 1))
    assert generate_default_dataset(config.data) == ["lab_rot000_g10"]
    assert "changed after it was written" in capsys.readouterr().out
    assert generate_default_dataset(config.data) == []


def test_a_damaged_generation_json_is_stale_and_its_lab_regenerated(tmp_path, capsys):
    """Garbage, a non-object or no fingerprint in a lab's generation.json (or one that cannot be read): that lab
    is written again, with one line saying why, never a traceback."""
    config = _config(tmp_path)
    generate_default_dataset(config.data)
    marker = dataset_path(tmp_path, "heldout_mirror") / FINGERPRINT_FILE
    good = marker.read_bytes()
    for damage, why in [
        (b"\xff\xfe garbage", "is not JSON"),
        (b'{"fingerprint": ', "is not JSON"),
        (b"[1, 2]", "holds no fingerprint"),
        (b"{}", "holds no fingerprint"),
        (b'{"fingerprint": 7}', "holds no fingerprint"),
        (None, "cannot be read"),  # a folder where the file should be
    ]:
        capsys.readouterr()
        if damage is None:
            marker.unlink()
            marker.mkdir()
        else:
            marker.write_bytes(damage)
        assert generate_default_dataset(config.data) == ["heldout_mirror"]
        assert f"regenerating lab 'heldout_mirror' in {str(tmp_path)!r}: damaged: its generation.json {why}" in (
            capsys.readouterr().out
        )
        assert marker.read_bytes() == good
    assert generate_default_dataset(config.data) == []


def test_facts_recorded_in_generation_json_are_under_the_digest(tmp_path):
    """What a generator records beside the fingerprint (the robosuite one: failed expert episodes, frames,
    seconds) is written before the digest: the dataset then reads as up to date, not as damaged."""
    config = _config(tmp_path)
    lab, generator = config.data.datasets.heldout_mirror, config.data.generator
    splits = {s: lab_episodes("heldout_mirror", lab, generator, config.data.image_size, s) for s in ("train", "val")}
    facts = {"failed_expert_episodes": 2, "frames": 40, "seconds": 1.5}
    write_rlds_dataset("heldout_mirror", lab, splits, config.data.image_size, "f00d", tmp_path, "test", facts)
    record = json.loads((dataset_path(tmp_path, "heldout_mirror") / FINGERPRINT_FILE).read_text())
    assert record["fingerprint"] == "f00d"
    assert {k: record[k] for k in facts} == facts
    assert stale_reason(tmp_path, "heldout_mirror", "f00d") is None
