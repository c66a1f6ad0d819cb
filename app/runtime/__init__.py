"""In-process state: per-patient sessions, their registry, the job runner, CPU offload, event fan-out."""
