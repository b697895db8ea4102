"""Shipped data sets (TAF-BW recordings and maps, the INTERACTION format sample), installed as
package data ``nabrt.data`` so that a wheel runs the demo like a source checkout. Each data set
keeps its licence and attribution beside it."""
