"""Trajectory predictors behind one interface (see `laced.predictors.base`)."""

from laced.predictors.base import OFF_MAP_LOG_PROB, History, Prediction, Predictor
from laced.predictors.cliff import CliffPredictor
from laced.predictors.cvm import CvmPredictor
from laced.predictors.lace import LacePredictor

__all__ = ["OFF_MAP_LOG_PROB", "History", "Prediction", "Predictor", "CvmPredictor", "LacePredictor", "CliffPredictor"]
