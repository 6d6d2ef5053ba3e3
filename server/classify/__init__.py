"""Small text classifiers shared by the emergency check and the referral check."""
