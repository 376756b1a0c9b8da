"""OpenIGTLink: lossless transport over pyigtl codecs."""
