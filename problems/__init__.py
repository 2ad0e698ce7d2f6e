"""Built-in problems: one file per problem, each defining ``PROBLEM = Problem(...)``."""
