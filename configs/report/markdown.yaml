title: null
formats: [md, json]
