"""gonio.acquisition"""
