"""resEMS estimator service (DESIGN §5): residual regressors and their model registry.

Modules: ``regressors`` (fit/predict, non-pickle artifacts), ``training`` (selections →
rows → both zone-group regressors, pure), ``registry`` (SQL metadata + content-addressed
artifacts), ``sources`` (the ``TrainingSource`` port and an in-memory fake), ``core`` (use
cases), ``app`` (FastAPI), ``settings``, ``synthetic`` (residual data with a known truth).
"""
