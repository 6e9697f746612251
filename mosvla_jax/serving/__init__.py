"""Serving a trained MoS-VLA to robots over the network (issue 18): protocol.py is the wire format and the
requests' checks."""
