"""The shared learning parts (see docs/ARCHITECTURE.md §2): risk measures, heads, channel, encoder, agent,
mixers, losses. Each algorithm is a composition of these."""
