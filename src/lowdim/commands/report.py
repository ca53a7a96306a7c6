"""lowdim report (issue 9; being written)."""
