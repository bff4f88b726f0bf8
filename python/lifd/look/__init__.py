"""Look: the VGGT-compatible geometry encoder E (GeoVGGT-R), its heads, losses and weights."""
