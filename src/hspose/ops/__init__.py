"""hspose.ops"""
