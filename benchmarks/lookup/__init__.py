"""The parts of ``benchmarks/lookup_scale.py`` (the entry point, with the CLI and the description of the
run): ``catalog`` (seeding and caching the catalog, the copy into PostgreSQL), ``workload`` (each kind's
requests and the check of their answers), ``client`` (the load: keep-alive readers, the evaluation
writer), ``phase`` (one measured phase and the CPU it cost), ``explain`` (query plans), ``backend`` (every
phase on one backend) and ``report`` (the result document and the summary)."""
