# @package _global_
# The paper's delayed-WMR run (section 4): the defaults as they are.
