name: intermediary
