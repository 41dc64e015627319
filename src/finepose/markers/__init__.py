"""CCC markers: synthetic images (:mod:`.render`) and sub-pixel detection (:mod:`.detect`)."""
