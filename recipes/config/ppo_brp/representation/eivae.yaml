# @package _global_
# EIVAE: each control period's event image (signed polarity, EIP's input) through a frozen convolutional VAE
# pretrained on the same flights' event images (eivae.* keys), its latent mean x3 [+ lateral] into BRP's MLP policy
representation:
  name: eivae
