"""Foundation: typed errors, conventions (frames, units, rounding), the bounded YAML reader, atomic writes,
progress lines. Imports nothing of the project."""
