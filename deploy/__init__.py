"""Putting the daemon on a Jetson: provisioning, certificates, access control."""
