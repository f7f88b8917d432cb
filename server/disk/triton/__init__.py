"""Transport: the NVIDIA Triton adapters (model.py files delegate here) and the server launcher."""
