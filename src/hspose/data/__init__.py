"""hspose.data"""
