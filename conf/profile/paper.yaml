# The paper's settings: no overrides.
overrides: {}
