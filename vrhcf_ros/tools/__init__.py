"""Tooling around the node: bag writer and player, the replay regression, the demo."""
