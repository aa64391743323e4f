"""Training of the Mask R-CNN crater detector (MobileNetV2 backbone)."""
