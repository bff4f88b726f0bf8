"""Imagine: anchored scene-token completion with temporal memory (paper §III-B, eq. 3-6, 14-15).

Modules, in dependency order: ``dit`` (time embedding, AdaLN DiT blocks with Anchor-Guided
Cross-Attention, and the exact K/V-blending algebra), ``memory`` (token-wise GRU and
memory-to-LST attention), ``fusion`` (FiLM fusion with alpha(u), the null condition),
``flow`` (rectified-flow loss, guidance, Euler integration, the FiLM-only readout) and
``model`` (:class:`lifd.imagine.model.Imagine`: ``step``, ``loss``, ``sample``).
"""
