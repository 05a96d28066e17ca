"""The shared learning parts (see docs/ARCHITECTURE.md §2): risk measures, heads, channel, encoder, agent,
mixers, losses. Each algorithm is a composition of these."""


def lookup(registry: dict[str, type], slot: str, name: str) -> type:
    """``registry[name]`` of a slot's registry (``MIXERS``, ``HEADS``, ...), or a ValueError naming the slot and
    the registered names: an unknown part name is an error, never a silent fallback."""
    if name not in registry:
        raise ValueError(f"unknown {slot} {name!r}; registered: {', '.join(registry)}")
    return registry[name]
