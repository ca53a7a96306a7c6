"""lowdim robustness (issue 9; being written)."""
