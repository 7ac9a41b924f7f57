"""Patches: fusing the traversals of changed tiles, building map patches, vetting them, their lifecycle
(save, supersede, approve, apply, roll back) and review pictures."""
