"""Models: the latent action model and its parts (NSVQ, ST-transformer, ViT encoder), LPIPS, optical flow."""
