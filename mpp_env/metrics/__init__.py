"""Metrics: open-loop forecasting metrics (`forecasting`) and closed-loop simulation metrics.

Kept free of imports so that `import mpp_env.metrics.<module>` loads only what it needs.
"""
