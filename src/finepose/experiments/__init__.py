"""Ready-made experiments on the twin (ISO cube test, seed 001 RRBC study)."""
