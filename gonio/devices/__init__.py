"""gonio.devices"""
