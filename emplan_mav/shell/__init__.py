"""The asyncio shell: links, daemon, QoS sinks, control socket, files.

The shell only moves messages between the world and the core.
"""
