"""The training data: arrays and the sampler (`arrays`), reading a job's snapshot from the store
(`store`), which records can train (`usable`), and synthetic data for tests and benchmarks."""
