"""NetVLAD training and export (torch; the `train` extra). Not imported by the serving path."""
