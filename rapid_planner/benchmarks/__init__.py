"""`rapid bench …` benchmarks: each module exposes `register(subparsers)`."""
