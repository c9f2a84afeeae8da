"""Multi-Transmotion: a pre-trained transformer for multimodal human motion prediction."""
