"""The project's benchmarks: the harness behind ``crackess bench`` (``benchmarks/harness``), scripts
and results. Not part of the installed library; run them from a checkout."""
