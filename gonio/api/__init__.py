"""gonio.api"""
