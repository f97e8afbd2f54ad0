"""hspose.model"""
