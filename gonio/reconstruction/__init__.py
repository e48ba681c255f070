"""gonio.reconstruction"""
