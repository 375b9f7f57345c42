"""Serving a policy to robots over openpi's websocket protocol: the wire format, the request schema, the batching
server and a client (docs/serving.md)."""
