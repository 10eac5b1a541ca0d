"""crackess.pipeline"""
