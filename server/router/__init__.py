"""Intent router: is a request a question (QA adapter) or a robot command (planner)?"""
