"""travmap service: the Zenoh bus, the asyncio orchestrator, the CLI and sinks."""
