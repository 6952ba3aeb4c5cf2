"""Features of a step's time series (paper, section 2.6): functions, registry, families,
extraction. Definitions, parameter choices, NaN policy and column names: docs/features.md.
Import the modules themselves: this file imports nothing, so reading the parameters does not
load numba."""
