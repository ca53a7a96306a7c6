"""Sub-commands of the ``lowdim`` console script, one module per area (see ``lowdim.cli``)."""
