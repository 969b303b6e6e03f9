"""What every stage shares: input checks, atomic writes, nearest neighbours, threads, ranks, progress and defaults."""
