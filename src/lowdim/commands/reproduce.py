"""lowdim reproduce (issue 9; being written)."""
