"""The DVC stage scripts (dvc.yaml runs ``python stages/<x>.py``), importable as ``stages.<x>`` too (tests)."""
