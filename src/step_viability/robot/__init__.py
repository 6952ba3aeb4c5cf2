"""The modified RABBIT five-link biped: parameters (`parameters`), equations of motion
(`model`) and the impact map (`impact`). Import from the modules."""
