"""mltfarm: a render farm for Metropolis Light Transport."""

__version__ = "0.1.0"
