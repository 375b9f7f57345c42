"""The policy: action normalisation, action heads over the video model, Euler/AR sampling, and `Policy.act`."""
