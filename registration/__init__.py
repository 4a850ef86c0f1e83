"""MEDPNet registration: pure algorithms (numpy / torch / Open3D in, result dataclasses out)."""
