"""Detectors turning image content into victim and obstacle hits (:class:`~sarmesh.vision.detection.Detection2D`)."""
