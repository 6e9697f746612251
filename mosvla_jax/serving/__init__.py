"""Serving a trained MoS-VLA to robots over websockets (issue 18): protocol.py (the msgpack wire format and the
requests' checks), skill_store.py (skills on disk), batcher.py (concurrent acts in one forward), server.py
(PolicyServer, ServerThread), client.py (PolicyClient); `python -m mosvla_jax.serving` starts a server."""
