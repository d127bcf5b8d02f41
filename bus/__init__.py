"""The transport: Zenoh sessions, the key-expression scheme and the msgpack wire format; nothing of the model."""
