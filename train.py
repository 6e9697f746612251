"""Train MoS-VLA (or the single-head baseline) from a config.

python train.py --config configs/tiny.py                 # MoS-VLA
python train.py --config configs/tiny.py:baseline        # one regression head, no coefficients
python train.py --config configs/tiny.py --config.train.steps=100 --config.workdir=runs/try
"""

from absl import app, flags
from ml_collections import config_flags

from mosvla_jax.cli import parse_flags, run_main

config_flags.DEFINE_config_file(
    "config", "configs/tiny.py", "Config file (`path.py` or `path.py:arg`).", lock_config=True
)


def main(argv: list[str]) -> None:
    """Train, then print where the checkpoints went."""
    del argv
    from mosvla_jax.training.config_checks import check_before_loading, validate_config

    config = flags.FLAGS.config
    # a bad value, a missing data directory or a batch whose images cannot fit is refused in a fraction of a
    # second, before jax and TensorFlow load
    validate_config(config)
    check_before_loading(config)
    from mosvla_jax.training.loop import train

    summary = train(config)
    if summary["already_complete"]:
        print(f"checkpoints: {summary['checkpoint_dir']}")
        return
    metrics = summary["final_metrics"]
    print(
        f"trained {config.method} for {summary['step']} steps in {summary['total_seconds']:.0f} s "
        f"(calibration {summary['calibration_seconds']:.0f} s); final loss {metrics.get('loss', float('nan')):.4f}, "
        f"L1 {metrics.get('l1', float('nan')):.4f}"
    )
    print(f"checkpoints: {summary['checkpoint_dir']}")


if __name__ == "__main__":
    app.run(run_main(main), flags_parser=parse_flags)
