"""Do: the MLP policy on slots, proprioception and language (eq. 7-8) and its language encoder."""
