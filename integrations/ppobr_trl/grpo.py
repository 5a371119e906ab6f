class GRPOBRTrainer: pass
