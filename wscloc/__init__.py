"""wscloc: weakly-supervised, sparse-view camera relocalization via radiance fields."""

__version__ = "0.1.0"
