"""hspose.evaluation"""
