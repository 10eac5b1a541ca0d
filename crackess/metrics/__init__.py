"""crackess.metrics"""
