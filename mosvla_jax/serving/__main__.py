"""Start the policy server: python -m mosvla_jax.serving --workdir runs/tiny/mos_vla (a trained MoS-VLA run), or
--openvla checkpoints/openvla-7b (a converted OpenVLA: act with one of its datasets, nothing to adapt)."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import gc
import os
import tempfile


def main() -> None:
    """Parse the flags, load the policy, serve until interrupted."""
    parser = argparse.ArgumentParser(description=__doc__)
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--workdir", help="a MoS-VLA run directory, or one checkpoint <run>/checkpoints/<step>")
    source.add_argument("--openvla", help="a converted OpenVLA checkpoint (python -m mosvla_jax.convert.openvla)")
    parser.add_argument("--dtype", default=None, help="--openvla only: compute dtype (bfloat16 on an accelerator)")
    parser.add_argument("--host", default="127.0.0.1", help="the address to bind (default: loopback only)")
    parser.add_argument("--port", type=int, default=8765)
    parser.add_argument(
        "--skills_dir", default=None, help="where skills are kept (default: <workdir>/skills; --openvla keeps none)"
    )
    parser.add_argument("--data_dir", default=None, help="override the run's data_dir (its tokenizer)")
    parser.add_argument("--max_batch", type=int, default=32)
    parser.add_argument("--max_wait_ms", type=float, default=5.0)
    parser.add_argument("--no_batching", action="store_true", help="one forward per act request")
    parser.add_argument(
        "--warm_up", type=int, nargs=2, metavar=("H", "W"), default=None, help="compile every batch size first"
    )
    parser.add_argument(
        "--max_message_mb",
        type=float,
        default=None,
        help="largest request (default: a 512-frame demonstration at the model's resolution, 8 to 128 MB)",
    )
    parser.add_argument(
        "--max_image_side", type=int, default=None, help="largest camera image side (default: 16x the model's)"
    )
    parser.add_argument(
        "--max_image_pixels", type=int, default=None, help="largest camera image (default: 64x the model's pixels)"
    )
    args = parser.parse_args()
    if args.max_message_mb is not None and not args.max_message_mb > 0:
        parser.error(f"--max_message_mb must be a positive number of megabytes, got {args.max_message_mb}")
    from mosvla_jax.cli import run_main
    from mosvla_jax.policy import MoSVLAPolicy
    from mosvla_jax.serving.servable import ServablePolicy, ServedOpenVLA
    from mosvla_jax.serving.server import PolicyServer

    def serve(_: list[str]) -> None:
        with contextlib.ExitStack() as stack:
            policy: ServablePolicy
            if args.openvla:
                policy = ServedOpenVLA.load(args.openvla, dtype=args.dtype)
                skills_dir = args.skills_dir or stack.enter_context(tempfile.TemporaryDirectory())
            else:
                policy = MoSVLAPolicy.load(args.workdir, data_dir=args.data_dir)
                skills_dir = args.skills_dir or os.path.join(args.workdir, "skills")
            run_server(policy, skills_dir)

    def run_server(policy: ServablePolicy, skills_dir: str) -> None:
        server = PolicyServer(
            policy,
            skills_dir,
            token=os.environ.get("MOSVLA_SERVE_TOKEN") or None,
            max_message_bytes=None if args.max_message_mb is None else int(args.max_message_mb * 2**20),
            max_image_side=args.max_image_side,
            max_image_pixels=args.max_image_pixels,
            max_batch=args.max_batch,
            max_wait_ms=args.max_wait_ms,
            batching=not args.no_batching,
        )

        if args.warm_up is not None:
            print(f"compiled {server.warm_up(tuple(args.warm_up))} batch sizes", flush=True)
        # Everything loaded so far (jax, TensorFlow, the model) lives as long as the server: out of the cyclic
        # collector's sight, a full collection no longer walks it, which stalled every robot for ~0.6 s
        # (benchmarks/README.md, "Policy server").
        gc.collect()
        gc.freeze()

        async def forever() -> None:
            listening = await server.start(args.host, args.port)
            host, port = listening.sockets[0].getsockname()[:2]
            print(f"serving model {policy.model_id} on ws://{host}:{port} ({len(server.skills)} skills)", flush=True)
            await listening.serve_forever()

        asyncio.run(forever())

    run_main(serve)([])


if __name__ == "__main__":
    main()
