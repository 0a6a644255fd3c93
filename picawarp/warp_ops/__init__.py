"""The one place where torch meets Warp: zero-copy views, streams, launches, autograd Functions."""
