"""arforcing: long-horizon navigation world models trained with AR Forcing.

The package is layered along the data path, from the on-disk format (`data`) through the model stack
(`tokenizers`, `models`, `diffusion`, `training`) to planning, evaluation and the applications
(`report`, `demo`, `play`, `commands`, `cli`); docs/design.md, "Layers", has the table.
"""

__version__ = "0.1.0"
