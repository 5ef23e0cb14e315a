"""Forecasting the next traverse-time map: baselines, GP, LSTM, ConvLSTM; metrics."""
