"""Trained models as a domain of their own: the registry (stored models, which one is served,
provenance and reproducibility), written by workers and read by the API; a model's figures said in
words (verdicts) and its model card."""
