"""Pipeline stages: one module per stage (`run(cfg, inputs, seed) -> Payload` + `main`), and the shared runner."""
