"""pyengine: streaming component-based facial expression transfer."""

__version__ = "0.1.0"
