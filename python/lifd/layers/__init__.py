"""Building blocks shared by the neural stages: attention with RoPE, MLPs, LoRA adapters."""
