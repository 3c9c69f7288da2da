"""Package: per-subject shards (MCAP, USD), the release manifest and its verification."""
