"""crackess.detect"""
