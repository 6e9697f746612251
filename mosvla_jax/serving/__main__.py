"""Start the policy server from a trained run: python -m mosvla_jax.serving --workdir runs/tiny/mos_vla."""

from __future__ import annotations

import argparse
import asyncio
import os

from mosvla_jax.serving.protocol import DEFAULT_MAX_MESSAGE_BYTES


def main() -> None:
    """Parse the flags, load the policy, serve until interrupted."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--workdir", required=True, help="a run directory, or one checkpoint <run>/checkpoints/<step>")
    parser.add_argument("--host", default="127.0.0.1", help="the address to bind (default: loopback only)")
    parser.add_argument("--port", type=int, default=8765)
    parser.add_argument("--skills_dir", default=None, help="where skills are kept (default: <workdir>/skills)")
    parser.add_argument("--data_dir", default=None, help="override the run's data_dir (its tokenizer)")
    parser.add_argument("--max_batch", type=int, default=32)
    parser.add_argument("--max_wait_ms", type=float, default=5.0)
    parser.add_argument("--no_batching", action="store_true", help="one forward per act request")
    parser.add_argument(
        "--warm_up", type=int, nargs=2, metavar=("H", "W"), default=None, help="compile every batch size first"
    )
    parser.add_argument("--max_message_mb", type=float, default=DEFAULT_MAX_MESSAGE_BYTES / 2**20)
    args = parser.parse_args()
    from mosvla_jax.cli import run_main
    from mosvla_jax.policy import MoSVLAPolicy
    from mosvla_jax.serving.server import PolicyServer

    def serve(_: list[str]) -> None:
        policy = MoSVLAPolicy.load(args.workdir, data_dir=args.data_dir)
        server = PolicyServer(
            policy,
            args.skills_dir or os.path.join(args.workdir, "skills"),
            token=os.environ.get("MOSVLA_SERVE_TOKEN") or None,
            max_message_bytes=int(args.max_message_mb * 2**20),
            max_batch=args.max_batch,
            max_wait_ms=args.max_wait_ms,
            batching=not args.no_batching,
        )

        if args.warm_up is not None:
            print(f"compiled {server.warm_up(tuple(args.warm_up))} batch sizes", flush=True)

        async def forever() -> None:
            listening = await server.start(args.host, args.port)
            host, port = listening.sockets[0].getsockname()[:2]
            print(f"serving model {policy.model_id} on ws://{host}:{port} ({len(server.skills)} skills)", flush=True)
            await listening.serve_forever()

        asyncio.run(forever())

    run_main(serve)([])


if __name__ == "__main__":
    main()
