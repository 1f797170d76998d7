"""Hall maps: the static obstacles of a court's hall, as data files (format in indoor-court.yaml)."""
