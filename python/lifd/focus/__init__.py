"""Focus: slot attention over the completed scene tokens (eq. 16-18), or the no_slots readout."""
