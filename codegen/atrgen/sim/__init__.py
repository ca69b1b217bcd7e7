"""Closed-loop simulation of two differential-drive transport robots carrying one object."""
