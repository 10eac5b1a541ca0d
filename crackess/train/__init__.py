"""crackess.train"""
