"""What both peers may know of a motor: the parameter dataclasses and estimate sets of each
kind (``pmsm``, ``srm``) and the Clarke and Park transforms (``transforms``)."""
