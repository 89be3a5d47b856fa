"""A run or a replay served live to Foxglove over its WebSocket protocol, and steered from it (docs/live.md)."""
