"""gonio.sim"""
