"""travmap wire formats: versioned msgpack messages with numpy payloads."""
