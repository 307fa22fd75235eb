"""Records every message on the bus to MCAP (lmuav.mcaplog), flushed each half second, rotated by size."""
